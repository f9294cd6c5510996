"""Codecs: what a plan becomes on the wire and what a receiver rebuilds from it (DESIGN section 5).

    python -c "from dmpc.codec import make_codec; c = make_codec('none'); print(c.latent_size(20))"

A codec maps plans (B, H, 2) in physical units to latents (B, L) and back. Learned codecs work
on plans normalised by the input box; `normalise`/`denormalise` are the one definition of that.
`make_codec` is the registry: `none` is built in, the ONNX codecs and baselines register
themselves through `register`.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Protocol

import numpy as np

from dmpc.formation import InputBox


class CodecError(ValueError):
    """A codec cannot be loaded, or a latent cannot be decoded (the receiver counts it invalid)."""


class Codec(Protocol):
    name: str
    latent_dtype: np.dtype  # dtype of the latent on the wire (little-endian)

    def supports(self, horizon: int) -> bool: ...

    def latent_size(self, horizon: int) -> int: ...

    def encode(self, plans: np.ndarray) -> np.ndarray:
        """Returns latents (B, L) for plans (B, H, 2) in physical units."""
        ...

    def decode(self, latents: np.ndarray, horizon: int) -> np.ndarray:
        """Returns plans (B, H, 2) in physical units; raises CodecError for invalid latents."""
        ...


def normalise(plans: np.ndarray, box: InputBox) -> np.ndarray:
    return plans / box.upper


def denormalise(plans: np.ndarray, box: InputBox) -> np.ndarray:
    return plans * box.upper


def check_latents(latents: np.ndarray, size: int, name: str) -> np.ndarray:
    """Returns latents as float64 (B, size); raises CodecError if malformed or not finite."""
    latents = np.asarray(latents)
    if latents.ndim != 2 or latents.shape[1] != size:
        raise CodecError(f"{name}: expected latents of shape (B, {size}), got {latents.shape}")
    if not np.all(np.isfinite(latents)):
        raise CodecError(f"{name}: latent contains NaN or Inf")
    return latents.astype(np.float64, copy=False)


class IdentityCodec:
    """`none`: the full plan as float64, 2H numbers (the paper's "no reduction")."""

    name = "none"
    latent_dtype = np.dtype("<f8")

    def __init__(self, box: InputBox | None = None):
        self.box = box or InputBox()

    def supports(self, horizon: int) -> bool:
        return horizon >= 1

    def latent_size(self, horizon: int) -> int:
        return 2 * horizon

    def encode(self, plans: np.ndarray) -> np.ndarray:
        plans = np.asarray(plans, dtype=np.float64)
        return plans.reshape(len(plans), -1)

    def decode(self, latents: np.ndarray, horizon: int) -> np.ndarray:
        latents = check_latents(latents, 2 * horizon, self.name)
        return latents.reshape(len(latents), horizon, 2)


CodecFactory = Callable[[InputBox, Path | None], Codec]
_REGISTRY: dict[str, CodecFactory] = {"none": lambda box, models: IdentityCodec(box)}


def register(name: str, factory: CodecFactory) -> None:
    _REGISTRY[name] = factory


def codec_names() -> list[str]:
    _load_plugins()
    return sorted(_REGISTRY)


def make_codec(name: str, box: InputBox | None = None, models_dir: Path | None = None) -> Codec:
    """Returns the codec called `name`; raises CodecError if unknown or not loadable."""
    _load_plugins()
    if name not in _REGISTRY:
        raise CodecError(f"unknown codec {name!r}; known: {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[name](box or InputBox(), models_dir)


def _load_plugins() -> None:
    # Baselines and ONNX codecs live in their own modules; importing registers them.
    for module in ("dmpc.baselines", "dmpc.onnx_codec"):
        try:
            __import__(module)
        except ModuleNotFoundError as err:
            if err.name != module:
                raise
