"""Benchmark every installed codec: encode / decode time per message and bytes on the wire.

    python -m training.bench --calls 2000          # Markdown rows for BENCHMARKS.md

Times are the median over `--calls` calls of the codec's public `encode` / `decode` (numpy in,
numpy out, including normalisation and checks), at batch 1 and batch 7 (= N - 1 peers of N = 8,
one call decoding all of them; the per-message time is that call divided by 7). Decode is timed at
H = 20, and at H = 25 for codecs that accept it. Run it on an idle machine: other load shows up.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from dmpc.codec import CodecError, codec_names, make_codec
from dmpc.onnx_codec import SCALED_SUFFIX
from schemas.wire import plan_message_size
from services.common.environment import configure_core


def median_us(fn, calls: int) -> float:
    """Returns the median wall time of fn() in microseconds after a warm-up."""
    for _ in range(max(50, calls // 10)):
        fn()
    times = np.empty(calls)
    for k in range(calls):
        t = time.perf_counter()
        fn()
        times[k] = time.perf_counter() - t
    return float(np.median(times) * 1e6)


def plans(batch: int, horizon: int) -> np.ndarray:
    """Returns smooth test plans (B, H, 2) inside the box."""
    t = np.linspace(0, 1, horizon)[None, :, None]
    return 0.5 * np.cos(np.pi * t + np.arange(batch)[:, None, None] * 0.3 + np.array([0.0, 1.0]))


def rows(names: list[str], calls: int) -> list[str]:
    """Returns Markdown table rows, one per codec and horizon."""
    decode_us: dict[tuple[str, int], float] = {}
    out = ["| codec | H | latent | wire bytes (latent) | plan message bytes | encode us (B=1) | decode us (B=1) "
           "| encode us/msg (B=7) | decode us/msg (B=7) |", "|---|---|---|---|---|---|---|---|---|"]
    for name in names:
        try:
            codec = make_codec(name)
        except CodecError as err:
            out.append(f"| {name} | - | unavailable: {err} | | | | | | |")
            continue
        for horizon in (20, 25, 30):  # 30: the variable-horizon codecs' second (30-step) decoder graph
            if not codec.supports(horizon):
                continue
            size = codec.latent_size(horizon)
            dtype = np.dtype(codec.latent_dtype)
            one, seven = plans(1, horizon), plans(7, horizon)
            z1, z7 = codec.encode(one), codec.encode(seven)
            enc1 = median_us(lambda c=codec, x=one: c.encode(x), calls)
            dec1 = median_us(lambda c=codec, z=z1, h=horizon: c.decode(z, h), calls)
            enc7 = median_us(lambda c=codec, x=seven: c.encode(x), calls) / 7
            dec7 = median_us(lambda c=codec, z=z7, h=horizon: c.decode(z, h), calls) / 7
            out.append(f"| {name} | {horizon} | {size} x {dtype.str} | {size * dtype.itemsize} "
                       f"| {plan_message_size(name, size, dtype)} | {enc1:.1f} | {dec1:.1f} | {enc7:.1f} | {dec7:.1f} |")
            decode_us[(name, horizon)] = dec1
    return out + targets(decode_us) + variant_ratios(decode_us)


def targets(decode_us: dict[tuple[str, int], float]) -> list[str]:
    """Returns a line per LSTM decoder comparing its H = 25 decode with the targets (2x SHRED's, 100 us)."""
    shred = decode_us.get(("shred", 20))
    lines = []
    for name in ("cell-lstm", "lstmp", "lstm-fflh", "lstm-ffl"):
        us = decode_us.get((name, 25))
        if us is None or shred is None:
            continue
        met = [t for t, ok in (("2x SHRED", us <= 2 * shred), ("100 us", us <= 100)) if ok]
        lines.append(f"- {name}: {us:.1f} us at H = 25 = {us / shred:.1f}x SHRED's {shred:.1f} us; "
                     f"target{'s' if len(met) != 1 else ''} met: {', '.join(met) or 'none'}")
    return _titled("Decode at batch 1 against the targets (how the graphs are built and why the relu-FFL decoders "
                   "stay above 2x: training/export.py and docs/CODECS.md):", lines)


# An improved (scaled) codec's decode may cost at most this multiple of its paper codec's (issue 14).
VARIANT_LIMIT = 1.2


def variant_ratios(decode_us: dict[tuple[str, int], float]) -> list[str]:
    """Returns a line per scaled variant (`<name>-s`) comparing its batch-1 decode with its paper codec's, same H."""
    lines = []
    for (name, horizon), us in sorted(decode_us.items()):
        paper = name.removesuffix(SCALED_SUFFIX)
        base = decode_us.get((paper, horizon))
        if paper == name or base is None:
            continue
        ratio = us / base
        lines.append(f"- {name}: {us:.1f} us at H = {horizon} = {ratio:.2f}x {paper}'s {base:.1f} us; "
                     f"target {VARIANT_LIMIT}x {'met' if ratio <= VARIANT_LIMIT else 'NOT met'}")
    return _titled("Decode at batch 1 of the scale-equivariant variants against their paper codecs (the same graph "
                   "and two or three nodes more: training/export.py):", lines)


def _titled(title: str, lines: list[str]) -> list[str]:
    """Returns lines under a paragraph title (nothing when there are no lines)."""
    return ["", title, "", *lines] if lines else []


def main(argv: list[str] | None = None) -> int:
    """Returns the exit code after printing the Markdown rows."""
    p = argparse.ArgumentParser(allow_abbrev=False, prog="bench", description="codec timings and wire sizes as Markdown rows")
    p.add_argument("--codecs", default=None, help="comma-separated (default: every registered codec)")
    p.add_argument("--calls", type=int, default=2000)
    args = p.parse_args(argv)
    names = args.codecs.split(",") if args.codecs else codec_names()
    print("\n".join(rows(names, args.calls)))
    return 0


if __name__ == "__main__":
    configure_core()
    raise SystemExit(main())
