"""DINO-WM (Zhou et al., "DINO-WM: World Models on Pre-trained Visual Features", 2024), at CPU scale.

The design of the paper, on the rig's stereo frames:

- **Encoder**: a ViT turning each image into patch tokens (B, P, D). The paper uses frozen
  DINOv2 weights; no registry package ships them (the ``dinov2`` wheel holds code only and
  fetches weights from a hub at run time), so this encoder is trained here as the encoder of an
  autoencoder on the task's frames (stage 1 of ``services.worldmodel.dinowm.train``) and then
  frozen, as DINO-WM freezes its encoder.
- **Decoder**: patch tokens back to an image: a ViT and a per-patch linear read-out added to a
  learned per-eye canvas (the fixed camera's static scene, so the tokens carry what moves rather
  than the table's wood grain, which a rank-D read-out per patch cannot hold), then a small
  convolutional clean-up of the patch seams. The paper trains its decoder on frozen features for
  visualisation; here the autoencoder's decoder serves, and it is what the lifting to particles
  reads.
- **Predictor**: a ViT over the patch tokens of the last ``history`` frames, both eyes; each token
  carries its frame's action and proprioception embeddings concatenated to its feature (the
  paper's conditioning), attention is causal over frames (a token sees its own frame and earlier
  ones within the history), and each frame's tokens predict the next frame's features. Trained
  with teacher forcing on the MSE of next-frame features (paper Eq. 2); rolled out
  autoregressively, its own predictions fed back. One departure, stated: the output is added to
  the current frame's features (a residual, zero at initialisation), so an untrained predictor
  starts at "nothing moves".

Proprioception is each arm's end-effector position; it advances by the action itself during a
rollout (the dataset contract: a tool moves by its commanded displacement).

Legend: B samples, F frames in the predictor's window, k rollout steps, E eyes (2), P patches per
eye, D feature width, H/W frame height/width, A action width (3 per arm), K arms.
"""

from __future__ import annotations

import dataclasses
import math

import torch
import torch.nn.functional as F
from torch import nn

from services.common.checks import at_least
from services.worldmodel.registry import register_arch

EYES = 2


@dataclasses.dataclass
class DinoWMConfig:
    """Architecture of the image world model (``--net KEY=VALUE`` sets any field but the first two).

    Attributes:
        materials: object material codes of the task (for the card; the model sees pixels).
        action_dim: A, 3 per arm.
        width, height: per-eye frame size; ``crop_top``, ``crop_height``: the rows of the 640 x 360
            render the frames keep (``services.worldmodel.dinowm.frames.FrameSpec``).
        patch: patch side in pixels (both sizes must be multiples of it).
        enc_dim, enc_layers, enc_heads: the encoder ViT (DINOv2-S: 384, 12, 6).
        dec_layers: decoder ViT blocks (width enc_dim).
        pred_dim, pred_layers, pred_heads: the predictor ViT (the paper: 6 layers, 16 heads).
        action_emb, proprio_emb: widths of the embeddings concatenated to every patch token.
        history: frames the predictor sees (the paper: 1-3).
        ffn_ratio: MLP width / model width in every block.
        ae_share: share of the training epochs (and of a wall-clock budget) spent on the
            autoencoder stage before the encoder is frozen.
    """

    materials: tuple[int, ...] = ()
    action_dim: int = 3
    width: int = 256
    height: int = 128
    crop_top: int = 20
    crop_height: int = 320
    patch: int = 16
    enc_dim: int = 64
    enc_layers: int = 3
    enc_heads: int = 4
    dec_layers: int = 2
    pred_dim: int = 128
    pred_layers: int = 3
    pred_heads: int = 4
    action_emb: int = 16
    proprio_emb: int = 16
    history: int = 1
    ffn_ratio: int = 2
    ae_share: float = 0.4

    def __post_init__(self) -> None:
        self.materials = tuple(int(m) for m in self.materials)
        if self.action_dim < 3 or self.action_dim % 3:
            raise ValueError(f"action_dim must be a positive multiple of 3, got {self.action_dim}")
        if self.patch < 2 or self.width % self.patch or self.height % self.patch:
            raise ValueError(f"width {self.width} and height {self.height} must be multiples of patch {self.patch}")
        for name, heads in (("enc_dim", "enc_heads"), ("pred_dim", "pred_heads")):
            if getattr(self, name) % getattr(self, heads):
                raise ValueError(f"{name} {getattr(self, name)} must be a multiple of {heads} {getattr(self, heads)}")
        at_least(self, 1, "enc_dim", "enc_layers", "enc_heads", "dec_layers", "pred_dim", "pred_layers", "pred_heads",
                 "action_emb", "proprio_emb", "history", "ffn_ratio")
        if not 0.0 < self.ae_share < 1.0:
            raise ValueError(f"ae_share must be in (0, 1), got {self.ae_share}")

    @property
    def grid(self) -> tuple[int, int]:
        """(rows, columns) of patches per eye."""
        return self.height // self.patch, self.width // self.patch

    @property
    def patches(self) -> int:
        """P, patches per eye."""
        return self.grid[0] * self.grid[1]

    @property
    def n_arms(self) -> int:
        return self.action_dim // 3


class Block(nn.Module):
    """Pre-norm transformer block; ``mask`` (S, S) bool, True = may attend."""

    def __init__(self, dim: int, heads: int, ffn_ratio: int):
        super().__init__()
        self.heads = heads
        self.ln1, self.ln2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.mlp = nn.Sequential(nn.Linear(dim, ffn_ratio * dim), nn.GELU(), nn.Linear(ffn_ratio * dim, dim))

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        B, S, D = x.shape
        q, k, v = self.qkv(self.ln1(x)).view(B, S, 3, self.heads, D // self.heads).permute(2, 0, 3, 1, 4)
        a = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)  # (B, heads, S, D/heads)
        x = x + self.proj(a.transpose(1, 2).reshape(B, S, D))
        return x + self.mlp(self.ln2(x))


def _pos(n: int, dim: int) -> nn.Parameter:
    return nn.Parameter(torch.randn(1, n, dim) * 0.02)


class Encoder(nn.Module):
    """(B, 3, H, W) images in [0, 1] -> (B, P, D) patch features (layer-normed)."""

    def __init__(self, cfg: DinoWMConfig):
        super().__init__()
        self.embed = nn.Conv2d(3, cfg.enc_dim, cfg.patch, cfg.patch)
        self.pos = _pos(cfg.patches, cfg.enc_dim)
        self.blocks = nn.ModuleList(Block(cfg.enc_dim, cfg.enc_heads, cfg.ffn_ratio) for _ in range(cfg.enc_layers))
        self.ln = nn.LayerNorm(cfg.enc_dim)

    def forward(self, img: torch.Tensor) -> torch.Tensor:
        x = self.embed((img - 0.5) * 4.0).flatten(2).transpose(1, 2) + self.pos  # (B, P, D)
        for blk in self.blocks:
            x = blk(x)
        return self.ln(x)


class Decoder(nn.Module):
    """(B, P, D) patch features of eye (B,) (0 left, 1 right) -> (B, 3, H, W) images in [0, 1]."""

    def __init__(self, cfg: DinoWMConfig):
        super().__init__()
        self.cfg = cfg
        self.inp = nn.Linear(cfg.enc_dim, cfg.enc_dim)
        self.pos = _pos(cfg.patches, cfg.enc_dim)
        self.eye = nn.Parameter(torch.zeros(EYES, 1, cfg.enc_dim))
        self.canvas = nn.Parameter(torch.zeros(EYES, 3, cfg.height, cfg.width))  # logits; set from data
        self.blocks = nn.ModuleList(Block(cfg.enc_dim, cfg.enc_heads, cfg.ffn_ratio) for _ in range(cfg.dec_layers))
        self.ln = nn.LayerNorm(cfg.enc_dim)
        self.pixels = nn.Linear(cfg.enc_dim, 3 * cfg.patch * cfg.patch)
        # patch seams would be false edges for stereo matching: a small convolutional clean-up
        self.refine = nn.Sequential(nn.Conv2d(3, 16, 3, padding=1), nn.GELU(), nn.Conv2d(16, 3, 3, padding=1))

    def forward(self, z: torch.Tensor, eye: torch.Tensor) -> torch.Tensor:
        c = self.cfg
        x = self.inp(z) + self.pos + self.eye[eye]
        for blk in self.blocks:
            x = blk(x)
        p = self.pixels(self.ln(x))  # (B, P, 3 * patch^2)
        img = self.canvas[eye] + F.fold(p.transpose(1, 2), (c.height, c.width), c.patch, stride=c.patch)
        return torch.sigmoid(img + self.refine(img))  # (B, 3, H, W)

    @torch.no_grad()
    def set_canvas(self, mean_left: torch.Tensor, mean_right: torch.Tensor) -> None:
        """Start the canvas at each eye's mean frame ((3, H, W) in [0, 1])."""
        for i, m in enumerate((mean_left, mean_right)):
            self.canvas[i] = torch.logit(m.clamp(0.02, 0.98))


def frame_causal_mask(frames: int, tokens: int, history: int, device=None) -> torch.Tensor:
    """(F * S, F * S) bool: a token of frame f may attend the tokens of frames f - history + 1 .. f."""
    f = torch.arange(frames, device=device).repeat_interleave(tokens)
    d = f[:, None] - f[None, :]
    return (d >= 0) & (d < history)


class Predictor(nn.Module):
    """Next-frame features from the features, actions and proprioception of a window of frames."""

    def __init__(self, cfg: DinoWMConfig):
        super().__init__()
        self.cfg = cfg
        S = EYES * cfg.patches
        self.action = nn.Linear(cfg.action_dim, cfg.action_emb)
        self.proprio = nn.Linear(cfg.action_dim, cfg.proprio_emb)
        self.inp = nn.Linear(cfg.enc_dim + cfg.action_emb + cfg.proprio_emb, cfg.pred_dim)
        self.pos = _pos(S, cfg.pred_dim)                    # patch and eye
        self.frame = _pos(cfg.history, cfg.pred_dim)        # place in the window
        self.blocks = nn.ModuleList(Block(cfg.pred_dim, cfg.pred_heads, cfg.ffn_ratio)
                                    for _ in range(cfg.pred_layers))
        self.ln = nn.LayerNorm(cfg.pred_dim)
        self.out = nn.Linear(cfg.pred_dim, cfg.enc_dim)
        nn.init.zeros_(self.out.weight)  # starts at "nothing moves" (residual output)
        nn.init.zeros_(self.out.bias)

    def forward(self, z: torch.Tensor, action: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """Args:
            z: (B, F, S, D) normalised features, S = 2 P, F <= history.
            action: (B, F, A) normalised action taken at each frame.
            proprio: (B, F, A) normalised end-effector positions at each frame.

        Returns:
            (B, F, S, D) predicted features of the frame after each.
        """
        B, Fr, S, D = z.shape
        if Fr > self.cfg.history:
            raise ValueError(f"window of {Fr} frames exceeds history {self.cfg.history}")
        cond = torch.cat([self.action(action), self.proprio(proprio)], -1)  # (B, F, Da + Dp)
        x = self.inp(torch.cat([z, cond.unsqueeze(2).expand(-1, -1, S, -1)], -1))  # (B, F, S, Dp)
        x = (x + self.pos.unsqueeze(1) + self.frame[:, :Fr].unsqueeze(2)).reshape(B, Fr * S, -1)
        mask = frame_causal_mask(Fr, S, self.cfg.history, z.device) if Fr > 1 else None
        for blk in self.blocks:
            x = blk(x, mask)
        return z + self.out(self.ln(x)).view(B, Fr, S, D)


class Norm(nn.Module):
    """Feature, action and proprioception normalisation (buffers; set from the training data).

    ``feat_mean``/``feat_std`` (D,): statistics of the frozen encoder's features, so the predictor
    and its loss work on unit-scale features; ``action_scale`` (scalar) the RMS action;
    ``proprio_center`` (A,) and ``proprio_scale`` (scalar) of the end-effector positions.
    """

    def __init__(self, cfg: DinoWMConfig):
        super().__init__()
        self.register_buffer("feat_mean", torch.zeros(cfg.enc_dim))
        self.register_buffer("feat_std", torch.ones(cfg.enc_dim))
        self.register_buffer("action_scale", torch.tensor(0.01))
        self.register_buffer("proprio_center", torch.zeros(cfg.action_dim))
        self.register_buffer("proprio_scale", torch.tensor(0.1))

    def set(self, **values) -> None:
        for key, v in values.items():
            getattr(self, key).copy_(torch.as_tensor(v, dtype=torch.float32))

    def as_dict(self) -> dict:
        return {k: v.tolist() for k, v in self.named_buffers()}


class DinoWM(nn.Module):
    """Encoder, decoder and predictor of the image world model (``arch`` "dinowm").

    Not a particle model: ``rollout`` over particles raises; the image interface is ``encode``,
    ``decode`` and ``rollout_features`` (and ``services.worldmodel.dinowm.evaluate`` lifts its
    images to particles for the tables).
    """

    kind = "dinowm"

    def __init__(self, cfg: DinoWMConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(cfg)
        self.decoder = Decoder(cfg)
        self.predictor = Predictor(cfg)
        self.norm = Norm(cfg)

    @staticmethod
    def to_images(frames: torch.Tensor) -> torch.Tensor:
        """(..., H, W, 3) uint8 -> (..., 3, H, W) float in [0, 1]."""
        return frames.movedim(-1, -3).float() / 255.0

    def encode(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        """(B, H, W, 3) uint8 pair -> (B, S, D) normalised features, S = 2 P (left eye first)."""
        B = left.shape[0]
        z = self.encoder(self.to_images(torch.cat([left, right])))  # (2B, P, D)
        z = torch.cat([z[:B], z[B:]], 1)
        return (z - self.norm.feat_mean) / self.norm.feat_std

    def decode(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, S, D) normalised features -> (left, right) (B, H, W, 3) uint8 images."""
        P = self.cfg.patches
        raw = z * self.norm.feat_std + self.norm.feat_mean
        B = z.shape[0]
        eye = torch.arange(EYES, device=z.device).repeat_interleave(B)
        img = self.decoder(torch.cat([raw[:, :P], raw[:, P:]]), eye)  # (2B, 3, H, W)
        img = (img.movedim(-3, -1) * 255.0).round().clamp(0, 255).to(torch.uint8)
        return img[:B], img[B:]

    def condition(self, action: torch.Tensor, proprio: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised (action, proprio) from metres."""
        n = self.norm
        return action / n.action_scale, (proprio - n.proprio_center) / n.proprio_scale

    def rollout_features(self, z0: torch.Tensor, proprio0: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Autoregressive latent rollout.

        Args:
            z0: (B, S, D) normalised features of the start frame.
            proprio0: (B, A) end-effector positions at the start (metres, arm a in 3a:3a+3).
            actions: (B, k, A) commanded displacements (metres).

        Returns:
            (B, k, S, D) predicted normalised features after each step.
        """
        B, k, _ = actions.shape
        h = self.cfg.history
        zs, props = [z0], [proprio0]
        for s in range(k):
            props.append(props[-1] + actions[:, s])
        out = []
        for s in range(k):
            lo = max(0, s + 1 - h)
            z = torch.stack(zs[lo:s + 1], 1)  # (B, F, S, D)
            a, p = self.condition(actions[:, lo:s + 1], torch.stack(props[lo:s + 1], 1))
            nxt = self.predictor(z, a, p)[:, -1]
            zs.append(nxt)
            out.append(nxt)
        return torch.stack(out, 1)

    def rollout(self, *args, **kwargs):
        raise ValueError("dinowm is an image world model: it predicts camera frames, not particles; use "
                         "services.worldmodel.dinowm.evaluate (frames in, lifted particles out)")


def n_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def warmup_cosine(step: int, total: int, warmup: int, floor: float) -> float:
    """Linear warm-up to 1, then cosine decay to ``floor`` at ``total`` (the trainer's schedule)."""
    if warmup and step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * progress))


register_arch("dinowm", DinoWMConfig, DinoWM)
