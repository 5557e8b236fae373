"""Decoder fuzzer: mutated payloads of every message type must decode or raise `WireError`.

    python bench/fuzz.py [--inputs 100000] [--seed 0] [--max-seconds 0] [--http 20000]

Starts from one valid encoded instance per registered message type (`samples.all_messages`),
mutates it and decodes the result as that type. Mutations are byte-level (flips, truncation,
deleted / inserted / duplicated slices, huge msgpack length headers, trailing garbage, random
bytes, another type's payload) and msgpack-level on the unpacked map (a field replaced by a value
of the wrong type, NaN / inf, huge or negative ints, deep nesting, a missing or unknown key, an
oversized payload) with ndarray maps targeted in particular (huge, negative, bool, float or
nested shapes; bad, foreign or non-string dtypes; short, long, NaN / inf / huge data; empty
arrays). One to three mutations are chained per input.

Outcomes: `ok` (decoded), `WireError`, any other exception (by type name) and `hang` (one decode
over 1 s of CPU; a decode still running after 10 s of CPU is interrupted). CPU time, not wall time:
on a shared machine, and at a low priority, a 10 ms decode can wait seconds for a core, which is the
scheduler's doing, not the decoder's (the slowest column is CPU time too). Prints a table per message type, a
total line, the first example of every other outcome, the time and the peak RSS. Exits 1 when any
outcome other than ok / WireError happened.

Then ``--http`` requests to every route of the planner's HTTP API (``bench/fuzz_http.py``), counted
by status class per route; only 2xx, 4xx and /readyz's 503 are acceptable.
"""

from __future__ import annotations

import argparse
import math
import random
import resource
import signal
import struct
import sys
import time
from collections import Counter, defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.common import messages as m  # noqa: E402
from services.common import samples  # noqa: E402
from services.common.codec import WireError  # noqa: E402

HANG_S = 1.0  # a decode taking more CPU seconds than this counts as a hang
INTERRUPT_S = 10  # a decode still running after this many CPU seconds is interrupted (and counts as a hang)
OVERSIZE_CAP = 16 << 20  # oversized payloads straddle min(MAX_BYTES, this): keeps memory modest
FIXED = ("ok", "WireError", "hang")

Tree = Any  # an unpacked msgpack value: dict, list, str, bytes, int, float, bool or None


class _Interrupted(BaseException):
    """Raised by SIGPROF inside a decode that runs past `INTERRUPT_S` of CPU (not an `Exception`)."""


# --- the payload under construction ---------------------------------------------------------


class Case:
    """One input being built: an unpacked tree (or raw bytes) plus splices of hand-made bytes.

    `splices` maps a placeholder string (put into the tree) to the raw msgpack bytes it stands
    for: nesting deeper than msgpack's packer allows is written by hand this way.
    """

    def __init__(self, tree: Tree | None, raw: bytes | None) -> None:
        self.tree = tree
        self.raw = raw
        self.splices: dict[str, bytes] = {}
        self.steps: list[str] = []

    def placeholder(self, raw: bytes) -> str:
        token = f"\x00fuzz-splice-{len(self.splices)}\x00"
        self.splices[token] = raw
        return token

    def payload(self) -> bytes:
        if self.tree is None:
            return self.raw
        out = msgpack.packb(self.tree, use_bin_type=True)
        for token, raw in self.splices.items():
            out = out.replace(msgpack.packb(token), raw)
        return out

    def to_raw(self) -> bytearray:
        """Switch to byte-level mutation of the packed payload."""
        if self.tree is not None:
            self.raw = self.payload()
            self.tree = None
        return bytearray(self.raw)


def copy_tree(x: Tree) -> Tree:
    if type(x) is dict:
        return {k: copy_tree(v) for k, v in x.items()}
    if type(x) is list:
        return [copy_tree(v) for v in x]
    return x


def slots(tree: Tree) -> list[tuple[dict | list, Any]]:
    """Every (container, key) of the tree where a value can be replaced (the ends of long lists)."""
    out: list[tuple[dict | list, Any]] = []
    stack = [tree]
    seen: set[int] = set()
    while stack:
        node = stack.pop()
        if id(node) in seen:  # a list repeated by reference is walked once
            continue
        seen.add(id(node))
        if type(node) is dict:
            items = list(node.items())
        else:
            items = list(enumerate(node)) if len(node) <= 64 else [
                *enumerate(node[:32]), *((len(node) - 32 + i, v) for i, v in enumerate(node[-32:]))]
        for k, v in items:
            out.append((node, k))
            if type(v) in (dict, list):
                stack.append(v)
    return out


def ndarray_maps(tree: Tree) -> list[dict]:
    return [node[k] for node, k in slots(tree)
            if type(node[k]) is dict and {"dtype", "shape", "data"} <= set(node[k])]


# --- values ----------------------------------------------------------------------------------


def deep_bytes(rng: random.Random) -> bytes:
    """Lists or maps nested `depth` deep, as raw msgpack (msgpack's packer stops at 512)."""
    depth = rng.choice([8, 31, 32, 33, 40, 100, 500, 999, 1000, 1023, 1024, 1025, 3000])
    kind = rng.choice(["list", "map", "mixed"])
    if kind == "list":
        head = b"\x91" * depth
    elif kind == "map":
        head = b"\x81\xa1k" * depth
    else:
        head = b"".join(b"\x91" if i % 2 else b"\x81\xa1k" for i in range(depth))
    return head + rng.choice([b"\xc0", b"\x00", b"\x90", b"\x80"])


def wrong_value(rng: random.Random, case: Case) -> Tree:
    """A value of a random kind: wrong types, edge numbers, long strings, deep nesting."""
    pick = rng.randrange(24)
    if pick == 0:
        return case.placeholder(deep_bytes(rng))
    if pick == 1:
        return rng.choice([None, True, False])
    if pick == 2:
        return rng.choice([0, 1, -1, 2, 255, 256, 65535, 65536, 2**31 - 1, 2**31, 2**32])
    if pick == 3:
        return rng.choice([2**62, 2**63 - 1, -(2**63), 2**64 - 1, -(2**31)])
    if pick == 4:
        return rng.choice([math.nan, math.inf, -math.inf, -math.nan])
    if pick == 5:
        return rng.choice([0.0, -0.0, 1.5, -1.0, 1e30, -1e30, 1e308, 5e-324, 1e6, 1e6 + 1, 101.0])
    if pick == 6:
        return rng.choice(["", "x", "final", "cost", "v", "<f4", "\u00e9\u4e2d\U0001f600", "\x00"])
    if pick == 7:
        return "a" * rng.choice([100, 1000, 70000])
    if pick == 8:
        return rng.randbytes(rng.randrange(0, 64))
    if pick == 9:
        return rng.choice([[], [0], [1, 2], [None], ["x"], [[]], [{}], [1.5, math.nan]])
    if pick == 10:
        return [0] * rng.choice([100, 65536])
    if pick == 11:
        return rng.choice([{}, {"k": 1}, {"v": 1}, {"id": 0}, {"": None}, {"x": [1, {"y": 2}]}])
    if pick == 12:
        return {"dtype": "<f4", "shape": [rng.randrange(4), 3], "data": rng.randbytes(12)}
    if pick == 13:
        return {"dtype": rng.choice(["<f4", "|u1", "<f8"]), "shape": [], "data": rng.randbytes(8)}
    if pick == 14:
        return rng.choice([{"dtype": "<f4"}, {"shape": [1]}, {"data": b""},
                           {"dtype": 1, "shape": 2, "data": 3}])
    if pick == 15:
        return [[rng.random() for _ in range(3)] for _ in range(rng.randrange(1, 5))]
    if pick == 16:
        return {f"k{i}": i for i in range(rng.choice([10, 1000]))}
    if pick == 17:
        code = rng.randrange(256).to_bytes(1, "big")  # any ext type, the reserved negative ones too
        return case.placeholder(rng.choice([b"\xd4" + code + b"\x00", b"\xc7\x00" + code,
                                            b"\xc7\x02" + code + b"ab"]))
    if pick == 18:
        return case.placeholder(b"\xd6\xff" + rng.randbytes(4))  # timestamp ext
    if pick == 19:
        return case.placeholder(rng.choice([b"\xc1", b"\xa3\xff\xfe\xfd", b"\xc4\x05ab"]))  # bad bytes
    if pick == 20:
        return rng.choice([-1, -2, -1000, -(2**40)])
    if pick == 21:
        return [[[] for _ in range(64)] for _ in range(rng.choice([4, 64]))]
    if pick == 22:
        return rng.choice(["perception", "stop", "reset", "bad_request", "ee_target", "joints"])
    return rng.random() * rng.choice([1, 10, 100, 1000])


SHAPES = [
    [2**62, 4], [4, 2**62], [2**62, 2**62], [2**64 - 1], [2**63], [2**32, 2**32], [-1, 3], [3, -1],
    [True, 3], [False, 3], [True], [2.0, 3], [math.nan, 3], ["3", 3], [[2], 3], [None, 3], [b"\x01", 3],
    [1] * 9, [1] * 64, [1] * 100, [], [0], [0, 3], [0, 0, 0], [0] * 8, [0, 2**64 - 1], [2**40, 0],
    [0, 2**62, 2**62], "3", 3, None, {"a": 1}, b"\x03",
]
DTYPES = [
    ",f4", "zz9", ">f4", "<f8", "<f2", "<f4 ", " <f4", "O", "|O", "V8", "|V4", "<U4", "", " ", "f4,f4",
    "(2,)f4", "<M8[s]", "<m8", "S0", "S4", "|b1", "?", "<c8", "float32", "f", "f4", "d", "<u1", "=u1",
    ">u1", "|u1", "<u2", ">u2", "<i4", "<i8", "[('a','<f4')]", "d" * 1000, "<f4\x00", "\u00e9",
    "i4, (2,3)f8", "<f4" * 50, "int", "np.float32", "V0",
]


def mutate_shape(rng: random.Random, arr: dict, case: Case) -> str:
    shape = arr["shape"]
    pick = rng.randrange(6)
    if pick == 5:  # an element count whose byte count wraps to 0 in int64, with empty data
        arr["shape"] = rng.choice([[2**62, 4], [2**61, 8], [4, 2**62], [2**63, 2], [2**32, 2**32],
                                   [2**64 - 1, 0]])
        arr["data"] = b""
        return f"shape={arr['shape']}, data empty"
    if pick == 0 and type(shape) is list and shape:
        i = rng.randrange(len(shape))
        new = list(shape)
        d = new[i] if type(new[i]) is int else 1
        new[i] = rng.choice([d + 1, d - 1, d * 2, 0, -d - 1, True, float(d)])
        if type(new[i]) is int:  # stay within what msgpack can carry
            new[i] = max(-(2**63), min(new[i], 2**64 - 1))
        arr["shape"] = new
    elif pick == 1 and type(shape) is list:
        arr["shape"] = list(reversed(shape)) if rng.random() < 0.5 else shape + [1]
    elif pick == 2:
        arr["shape"] = case.placeholder(deep_bytes(rng))
    else:
        arr["shape"] = copy_tree(rng.choice(SHAPES))
    return f"shape={short(arr['shape'])}"


def mutate_dtype(rng: random.Random, arr: dict, case: Case) -> str:
    if rng.random() < 0.15:
        arr["dtype"] = wrong_value(rng, case)
    else:
        arr["dtype"] = rng.choice(DTYPES)
    return f"dtype={short(arr['dtype'])}"


def float_fill(rng: random.Random, dtype: Any, n_bytes: int) -> bytes:
    """`n_bytes` of one special float value (or random bytes) for a float dtype."""
    value = rng.choice([math.nan, math.inf, -math.inf, 1e30, -1e30, 3.4e38, 1e6, 1e6 * 1.01, 101.0, -0.0])
    if dtype == "<f4" and n_bytes % 4 == 0:
        return struct.pack("<f", value) * (n_bytes // 4)
    if dtype == "<f8" and n_bytes % 8 == 0:
        return struct.pack("<d", value) * (n_bytes // 8)
    return rng.randbytes(n_bytes)


def mutate_data(rng: random.Random, arr: dict, case: Case) -> str:
    data = arr["data"]
    n = len(data) if isinstance(data, bytes) else 0
    pick = rng.randrange(8)
    if pick == 0:
        arr["data"] = data[: rng.randrange(n + 1)] if isinstance(data, bytes) else b""
        return "data truncated"
    if pick == 1:
        extra = rng.randbytes(rng.choice([1, 3, 4, 8, 12, 100]))
        arr["data"] = (data if isinstance(data, bytes) else b"") + extra
        return "data extended"
    if pick in (2, 3):  # one special value in place, or all of it
        if rng.random() < 0.5 and n >= 8:
            width = 4 if arr.get("dtype") == "<f4" else 8
            k = rng.randrange(n // width) * width
            arr["data"] = data[:k] + float_fill(rng, arr.get("dtype"), width) + data[k + width:]
        else:
            arr["data"] = float_fill(rng, arr.get("dtype"), n)
        return "data special floats"
    if pick == 4:
        arr["data"] = rng.randbytes(n)
        return "data random"
    if pick == 5:  # an empty array: first dimension 0
        if type(arr.get("shape")) is list and arr["shape"]:
            arr["shape"] = [0, *arr["shape"][1:]]
        arr["data"] = b""
        return "empty array"
    if pick == 6:
        arr["data"] = wrong_value(rng, case)
        return f"data={short(arr['data'])}"
    del arr[rng.choice(["dtype", "shape", "data"])]
    arr[rng.choice(["extra", "dtype2", ""])] = wrong_value(rng, case)
    return "ndarray key removed"


def mutate_ndarray(rng: random.Random, case: Case) -> str:
    arrays = ndarray_maps(case.tree)
    if not arrays:
        return mutate_replace(rng, case)
    arr = rng.choice(arrays)
    return rng.choice([mutate_shape, mutate_dtype, mutate_data, mutate_data])(rng, arr, case)


def mutate_replace(rng: random.Random, case: Case) -> str:
    places = slots(case.tree)
    if not places:
        return "nothing to replace"
    node, key = rng.choice(places)
    node[key] = wrong_value(rng, case)
    return f"{key!s:.20}={short(node[key])}"


def mutate_keys(rng: random.Random, case: Case) -> str:
    maps = [case.tree] + [n[k] for n, k in slots(case.tree) if type(n[k]) is dict]
    node = rng.choice(maps)
    if node and rng.random() < 0.6:
        key = rng.choice(list(node))
        del node[key]
        return f"removed {key!s:.20}"
    node[rng.choice(["extra", "v", "stamp", "points", "x" * 300])] = wrong_value(rng, case)
    return "added key"


def mutate_swap(rng: random.Random, case: Case) -> str:
    places = slots(case.tree)
    if len(places) < 2:
        return "nothing to swap"
    (n1, k1), (n2, k2) = rng.sample(places, 2)
    try:
        n1[k1], n2[k2] = copy_tree(n2[k2]), copy_tree(n1[k1])
    except (KeyError, IndexError):  # one slot lay inside the other
        return "swap skipped"
    return f"swapped {k1!s:.12} and {k2!s:.12}"


def mutate_foreign(rng: random.Random, case: Case, others: list[Tree]) -> str:
    """A field (or the whole message) replaced by the map of another message type."""
    other = copy_tree(rng.choice(others))
    places = slots(case.tree)
    if places and rng.random() < 0.7:
        node, key = rng.choice(places)
        node[key] = other
        return f"{key!s:.20}=foreign map"
    case.tree = other
    return "foreign message"


def mutate_oversize(rng: random.Random, case: Case, limit: int) -> str:
    target = min(limit, OVERSIZE_CAP) + rng.randrange(-16, 17)
    case.tree["zz_pad"] = b""
    pad = target - len(case.payload()) - 5  # bin32 header
    case.tree["zz_pad"] = b"\x00" * max(pad, 0)
    return f"padded to ~{target} bytes"


def mutate_bytes(rng: random.Random, case: Case, others: list[bytes]) -> str:
    buf = case.to_raw()
    n = len(buf)
    pick = rng.randrange(11)
    if pick == 0 and n:
        for _ in range(rng.randint(1, 16)):
            buf[rng.randrange(n)] = rng.randrange(256)
        what = "bytes flipped"
    elif pick == 1 and n:
        for _ in range(rng.randint(1, 8)):
            buf[rng.randrange(n)] ^= 1 << rng.randrange(8)
        what = "bits flipped"
    elif pick == 2:
        buf = buf[: rng.randrange(n + 1)]
        what = "truncated"
    elif pick == 3 and n:
        i = rng.randrange(n)
        del buf[i: i + rng.randint(1, 64)]
        what = "slice deleted"
    elif pick == 4:
        i = rng.randrange(n + 1)
        buf[i:i] = rng.randbytes(rng.randint(1, 32))
        what = "bytes inserted"
    elif pick == 5 and n:
        i = rng.randrange(n)
        buf[i:i] = buf[i: i + rng.randint(1, 256)]
        what = "slice duplicated"
    elif pick == 6 and n:
        i = rng.randrange(n)
        head = rng.choice([b"\xdd\xff\xff\xff\xff", b"\xdf\xff\xff\xff\xff", b"\xc6\xff\xff\xff\xff",
                           b"\xdb\xff\xff\xff\xff", b"\xdc\xff\xff", b"\xde\xff\xff", b"\xc6\x7f\xff\xff\xff",
                           b"\xc1", b"\xd4\x01", b"\xc7\xff\x02", b"\xcf\xff\xff\xff\xff\xff\xff\xff\xff"])
        buf[i: i + len(head)] = head
        what = "huge header"
    elif pick == 7:
        buf += rng.choice([b"\x00", b"\xc0", rng.randbytes(rng.randint(1, 16)), bytes(buf[:8])])
        what = "trailing bytes"
    elif pick == 8:
        buf = bytearray(rng.randbytes(rng.randrange(0, 256)))
        what = "random bytes"
    elif pick == 9:
        buf = bytearray(rng.choice(others))
        what = "another type's payload"
    else:
        head = b"\x81\xa1v\x01" if rng.random() < 0.5 else b""  # inside a map with "v": 1, or bare
        buf = bytearray(head + deep_bytes(rng))
        what = "deep payload"
    case.raw = bytes(buf)
    return what


def short(x: Any) -> str:
    text = repr(x) if not isinstance(x, str) or len(x) < 40 else repr(x[:37] + "...")
    return text if len(text) <= 40 else text[:37] + "..."


# --- the run ---------------------------------------------------------------------------------


def build_case(rng: random.Random, payload: bytes, tree: Tree, limit: int,
               trees: list[Tree], payloads: list[bytes]) -> Case:
    """A valid payload with one to three mutations applied."""
    case = Case(copy_tree(tree), None)
    structural: list[tuple[float, Callable[[], str]]] = [
        (0.30, lambda: mutate_ndarray(rng, case)),
        (0.25, lambda: mutate_replace(rng, case)),
        (0.10, lambda: mutate_keys(rng, case)),
        (0.05, lambda: mutate_swap(rng, case)),
        (0.05, lambda: mutate_foreign(rng, case, trees)),
        (0.002, lambda: mutate_oversize(rng, case, limit)),
    ]
    for _ in range(rng.choice([1, 1, 1, 2, 2, 3])):
        if case.tree is not None and type(case.tree) is dict and rng.random() < 0.7:
            r = rng.random() * sum(w for w, _ in structural)
            for weight, fn in structural:
                r -= weight
                if r <= 0:
                    break
            case.steps.append(fn())
        else:
            case.steps.append(mutate_bytes(rng, case, payloads))
    return case


def decode_once(cls: type[m.Message], payload: bytes) -> tuple[str, float, str]:
    """(outcome, CPU seconds, detail) of one decode."""
    signal.setitimer(signal.ITIMER_PROF, INTERRUPT_S)  # the process's CPU time: the decoder is its only thread
    t0 = time.thread_time()
    try:
        cls.decode(payload)
        outcome, detail = "ok", ""
    except WireError:
        outcome, detail = "WireError", ""
    except _Interrupted:
        outcome, detail = "hang", f"interrupted after {INTERRUPT_S} s"
    except Exception as exc:  # what the fuzzer is looking for
        outcome, detail = type(exc).__name__, str(exc)[:200]
    finally:
        signal.setitimer(signal.ITIMER_PROF, 0)
    dt = time.thread_time() - t0
    if dt > HANG_S and outcome != "hang":
        outcome, detail = "hang", f"{dt:.2f} s of CPU ({outcome})"
    return outcome, dt, detail


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--inputs", type=int, default=100_000, help="mutated payloads to decode in all")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-seconds", type=float, default=0.0,
                        help="stop early after this many seconds (0: no limit)")
    parser.add_argument("--http", type=int, default=20_000,
                        help="mutated requests to the planner's HTTP routes after the decoder (0: none)")
    args = parser.parse_args()

    def on_alarm(signum, frame):
        raise _Interrupted

    signal.signal(signal.SIGPROF, on_alarm)
    rng = random.Random(args.seed)
    types = m.message_types()
    seeds = {type(x).NAME: x for x in samples.all_messages(seed=args.seed)}
    missing = set(types) - set(seeds)
    if missing:
        print(f"no valid sample for {sorted(missing)}", file=sys.stderr)
        return 2
    names = sorted(types)
    payloads = {name: seeds[name].encode() for name in names}
    trees = {name: msgpack.unpackb(payloads[name], raw=False) for name in names}
    for name in names:  # the starting points must themselves decode
        types[name].decode(payloads[name])
    setup_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux

    counts: dict[str, Counter] = {name: Counter() for name in names}
    slowest: dict[str, float] = defaultdict(float)
    examples: dict[str, str] = {}
    mutator_errors = 0
    t_start = time.perf_counter()
    done = 0
    while done < args.inputs:
        if args.max_seconds and time.perf_counter() - t_start > args.max_seconds:
            break
        name = names[done % len(names)]
        cls = types[name]
        try:
            case = build_case(rng, payloads[name], trees[name], cls.MAX_BYTES,
                              list(trees.values()), list(payloads.values()))
            payload = case.payload()
        except Exception as exc:  # the fuzzer's own fault (a mutation msgpack cannot pack): redraw
            mutator_errors += 1
            examples.setdefault("mutator", f"{type(exc).__name__}: {exc}")
            continue
        outcome, dt, detail = decode_once(cls, payload)
        counts[name][outcome] += 1
        slowest[name] = max(slowest[name], dt)
        if outcome not in ("ok", "WireError") and outcome not in examples:
            examples[outcome] = f"{name} after {' + '.join(case.steps)}: {detail}"
        done += 1
    elapsed = time.perf_counter() - t_start

    others = sorted({o for c in counts.values() for o in c} - set(FIXED))
    print(f"\ndecoder fuzz: {done} inputs, seed {args.seed}, {elapsed:.1f} s "
          f"({done / max(elapsed, 1e-9):.0f} decodes/s)")
    header = (f"{'message':<18} {'inputs':>7} {'ok':>7} {'WireError':>10} {'other':>6} {'hang':>5} "
              f"{'slowest':>9}")
    print(header)
    print("-" * len(header))
    total: Counter = Counter()
    for name in names:
        c = counts[name]
        total.update(c)
        n_other = sum(c[o] for o in others)
        print(f"{name:<18} {sum(c.values()):>7} {c['ok']:>7} {c['WireError']:>10} {n_other:>6} "
              f"{c['hang']:>5} {slowest[name] * 1e3:>7.1f}ms")
    n_other = sum(total[o] for o in others)
    print("-" * len(header))
    print(f"{'total':<18} {sum(total.values()):>7} {total['ok']:>7} {total['WireError']:>10} {n_other:>6} "
          f"{total['hang']:>5} {max(slowest.values(), default=0.0) * 1e3:>7.1f}ms")
    for o in others:
        print(f"other outcome {o}: {total[o]}")
    for outcome, text in examples.items():
        print(f"first {outcome}: {text}")
    if mutator_errors:
        print(f"mutations that could not be packed (redrawn): {mutator_errors}")
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
    print(f"peak RSS {peak_mb:.0f} MiB ({setup_mb:.0f} MiB after setup)")
    bad = n_other + total["hang"]
    if args.http:
        bad += http_fuzz(args.http, args.seed)
    return 1 if bad else 0


def http_fuzz(n: int, seed: int) -> int:
    """Run ``fuzz_http`` and print its table; returns the count of outcomes other than 2xx / 4xx."""
    import logging

    import fuzz_http

    logging.disable(logging.WARNING)  # the app logs every refused request once per kind; the table says it all
    t0 = time.perf_counter()
    outcomes, by_route, slowest, examples = fuzz_http.run(n, seed)
    elapsed = time.perf_counter() - t0
    print(f"\nHTTP fuzz: {sum(outcomes.values())} requests to the planner API, seed {seed}, {elapsed:.1f} s, "
          f"slowest {slowest * 1e3:.1f} ms of CPU")
    kinds = sorted(set(outcomes), key=lambda k: (k not in fuzz_http.ACCEPTED, k))
    print(f"{'method route':<22} " + " ".join(f"{k:>8}" for k in kinds))
    for route in sorted(by_route):
        print(f"{route:<22} " + " ".join(f"{by_route[route][k]:>8}" for k in kinds))
    print(f"{'total':<22} " + " ".join(f"{outcomes[k]:>8}" for k in kinds))
    for outcome, text in examples.items():
        print(f"first {outcome}: {text}")
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak RSS {peak_mb:.0f} MiB")
    return sum(v for k, v in outcomes.items() if k not in fuzz_http.ACCEPTED)


if __name__ == "__main__":
    sys.exit(main())
