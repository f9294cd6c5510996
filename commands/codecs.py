"""`dmpc codecs`: every codec this installation has, with its wire size, horizons and versions.

    dmpc codecs
    dmpc codecs --json --versions runs/live/codec-versions     # with the versions a codec server stored there

A learned codec whose bundle is missing or broken is listed as unavailable, with the reason. Reads the bundles
as the codec server does (services/codec_server/store.py); needs no torch.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from commands.cli import _Parser
from services.common.errors import UsageError


def parser() -> argparse.ArgumentParser:
    """Returns the parser of `dmpc codecs`."""
    p = _Parser(allow_abbrev=False, prog="dmpc codecs", description="list installed codecs")
    p.add_argument("--json", action="store_true")
    p.add_argument("--models", default=None, help="folder of codec bundles (default: the shipped models/)")
    p.add_argument("--versions", default=None, help="folder of uploaded versions, as the codec server's --versions")
    return p


def main(argv: list[str]) -> int:
    """Returns the exit code of `dmpc codecs [--json] [--models DIR]`: lists every codec and its state."""
    try:
        args = parser().parse_args(argv)
    except UsageError as err:
        print(str(err), file=sys.stderr)
        return 2
    from dmpc.codec import CodecError, codec_names, make_codec
    from dmpc.onnx_codec import default_models_dir
    from schemas.codec import BundleError
    from services.codec_server.store import CodecStore

    try:
        store = CodecStore(args.models or default_models_dir(), args.versions)
    except (BundleError, ValueError, OSError) as err:
        print(f"dmpc codecs: {err}", file=sys.stderr)
        return 2
    rows = []
    for name in codec_names():
        row: dict = {"name": name, "versions": store.versions(name) or [1], "latest": store.latest(name) or 1}
        try:
            codec = make_codec(name, models_dir=Path(args.models) if args.models else None)
            ok = [k for k in range(1, 129) if codec.supports(k)]
            h = 20 if 20 in ok else ok[0]
            row.update(status="ok", latent_size_h20=codec.latent_size(h), latent_dtype=codec.latent_dtype.str,
                       wire_bytes_h20=codec.latent_size(h) * codec.latent_dtype.itemsize, horizons=[ok[0], ok[-1]])
            manifest = getattr(codec, "manifest", None)
            if manifest:
                row["validation_loss"] = manifest.get("validation_loss")
        except CodecError as err:
            row.update(status="unavailable", error=str(err))
        rows.append(row)
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        for r in rows:
            if r["status"] == "ok":
                lo, hi = r["horizons"]
                val = f" val MSE {r['validation_loss']:.2e}" if r.get("validation_loss") is not None else ""
                versions = ",".join(map(str, r["versions"]))
                print(f"{r['name']:12s} latent {r['latent_size_h20']:3d} x {r['latent_dtype']} = {r['wire_bytes_h20']:4d} B"
                      f" at H=20, H {lo}..{hi}{val}, versions {versions}")
            else:
                print(f"{r['name']:12s} unavailable: {r['error']}")
    return 0
