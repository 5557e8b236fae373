"""The DINO-WM baseline (Zhou et al. 2024): a world model over patch features of images.

``frames``: the small stereo frames of a dataset's episodes (rendered by replaying them);
``model``: encoder, decoder and the action-conditioned causal ViT predictor; ``train``: the
two-stage training behind ``pf train --model dinowm``; ``lift``: decoded images to particles
through the project's stereo perception; ``evaluate``: its rows of ``pf eval``.
"""
