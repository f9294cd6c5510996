"""Baseline codecs a sceptical reviewer asks for, behind the same interface (numpy only).

    python -c "from dmpc.codec import make_codec; c = make_codec('dct10'); print(c.latent_size(20))"

- `f32`, `f16`: the full plan (normalised by the input box) quantised to float32 / float16, 2H numbers.
- `dct10`: the first 5 orthonormal DCT-II coefficients of each input channel, 10 numbers, no training.
- `pca10`: 10 principal components fitted on the codecs' H = 20 training data; its mean and
  component matrix ship as .npy files in models/pca10/ with a manifest (sha256 checked at load).
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

import numpy as np

from dmpc.codec import CodecError, check_latents, denormalise, normalise, register
from dmpc.formation import InputBox


def _check_plans(plans: np.ndarray, name: str) -> np.ndarray:
    plans = np.asarray(plans, dtype=np.float64)
    if plans.ndim != 3 or plans.shape[2] != 2:
        raise CodecError(f"{name}: expected plans (B, H, 2), got {plans.shape}")
    return plans


class QuantisedCodec:
    """`f32` / `f16`: every number of the normalised plan, rounded to a smaller float."""

    def __init__(self, dtype: str, box: InputBox | None = None):
        self.latent_dtype = np.dtype(dtype)
        self.name = f"f{8 * self.latent_dtype.itemsize}"
        self.box = box or InputBox()

    def supports(self, horizon: int) -> bool:
        return horizon >= 1

    def latent_size(self, horizon: int) -> int:
        return 2 * horizon

    def encode(self, plans: np.ndarray) -> np.ndarray:
        """Returns the normalised plans (B, 2H) in the latent dtype."""
        plans = _check_plans(plans, self.name)
        return normalise(plans, self.box).reshape(len(plans), -1).astype(self.latent_dtype)

    def decode(self, latents: np.ndarray, horizon: int) -> np.ndarray:
        """Returns plans (B, H, 2) in physical units."""
        z = check_latents(latents, 2 * horizon, self.name)
        return denormalise(z.reshape(len(z), horizon, 2), self.box)


@cache
def dct_basis(horizon: int) -> np.ndarray:
    """Returns the orthonormal DCT-II matrix (H, H): row k is the k-th cosine."""
    n = np.arange(horizon)
    basis = np.cos(np.pi * (n[None, :] + 0.5) * n[:, None] / horizon) * np.sqrt(2.0 / horizon)
    basis[0] /= np.sqrt(2.0)
    return basis


class DctCodec:
    """`dct10`: the lowest `per_channel` DCT coefficients of v and omega (float32)."""

    latent_dtype = np.dtype("<f4")

    def __init__(self, box: InputBox | None = None, per_channel: int = 5):
        self.box, self.k = box or InputBox(), per_channel
        self.name = f"dct{2 * per_channel}"

    def supports(self, horizon: int) -> bool:
        return horizon >= self.k

    def latent_size(self, horizon: int) -> int:
        return 2 * self.k

    def encode(self, plans: np.ndarray) -> np.ndarray:
        """Returns [coefficients of v (k), coefficients of omega (k)] (B, 2k)."""
        plans = _check_plans(plans, self.name)
        if not self.supports(plans.shape[1]):
            raise CodecError(f"{self.name}: horizon {plans.shape[1]} < {self.k}")
        coeffs = np.einsum("kh,bhc->bck", dct_basis(plans.shape[1])[: self.k], normalise(plans, self.box))
        return coeffs.reshape(len(plans), -1).astype(self.latent_dtype)

    def decode(self, latents: np.ndarray, horizon: int) -> np.ndarray:
        """Returns the plans (B, H, 2) the truncated cosine series describes."""
        if not self.supports(horizon):
            raise CodecError(f"{self.name}: horizon {horizon} < {self.k}")
        z = check_latents(latents, 2 * self.k, self.name).reshape(-1, 2, self.k)
        return denormalise(np.einsum("kh,bck->bhc", dct_basis(horizon)[: self.k], z), self.box)


def fit_pca(plans: np.ndarray, components: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Returns (mean (2H,), components (k, 2H)) of normalised plans (S, H, 2), by SVD."""
    x = plans.reshape(len(plans), -1).astype(np.float64)
    mean = x.mean(axis=0)
    _, _, vt = np.linalg.svd(x - mean, full_matrices=False)
    return mean, vt[:components]


class PcaCodec:
    """`pca10`: the normalised plan projected on 10 fitted components (float32 latents)."""

    latent_dtype = np.dtype("<f4")

    def __init__(self, mean: np.ndarray, components: np.ndarray, box: InputBox | None = None, name: str = "pca10"):
        self.mean, self.components, self.box, self.name = mean, components, box or InputBox(), name
        self.horizon = len(mean) // 2
        if components.ndim != 2 or components.shape[1] != len(mean) or len(mean) % 2:
            raise CodecError(f"{name}: component matrix {components.shape} does not fit mean {mean.shape}")

    @classmethod
    def load(cls, bundle: Path, box: InputBox | None = None) -> PcaCodec:
        """Returns the codec stored in a bundle folder; raises CodecError if missing or corrupt."""
        from dmpc.onnx_codec import read_manifest

        manifest = read_manifest(bundle, "pca")
        try:
            mean = np.load(bundle / "mean.npy", allow_pickle=False)
            comps = np.load(bundle / "components.npy", allow_pickle=False)
        except (OSError, ValueError) as err:
            raise CodecError(f"codec bundle {bundle}: cannot read arrays ({err})") from None
        if comps.shape[0] != manifest.get("latent_size"):
            raise CodecError(f"codec bundle {bundle}: {comps.shape[0]} components, manifest says {manifest.get('latent_size')}")
        return cls(mean, comps, box, str(manifest.get("name", bundle.name)))

    def supports(self, horizon: int) -> bool:
        return horizon == self.horizon

    def latent_size(self, horizon: int) -> int:
        return len(self.components)

    def encode(self, plans: np.ndarray) -> np.ndarray:
        """Returns the component scores (B, 10)."""
        plans = _check_plans(plans, self.name)
        if not self.supports(plans.shape[1]):
            raise CodecError(f"{self.name}: fitted for H = {self.horizon}, got {plans.shape[1]}")
        x = normalise(plans, self.box).reshape(len(plans), -1)
        return ((x - self.mean) @ self.components.T).astype(self.latent_dtype)

    def decode(self, latents: np.ndarray, horizon: int) -> np.ndarray:
        """Returns plans (B, H, 2) rebuilt from the scores."""
        if not self.supports(horizon):
            raise CodecError(f"{self.name}: fitted for H = {self.horizon}, got {horizon}")
        z = check_latents(latents, len(self.components), self.name)
        return denormalise((z @ self.components + self.mean).reshape(len(z), horizon, 2), self.box)


def _pca_factory(box: InputBox, models_dir: Path | None) -> PcaCodec:
    from dmpc.onnx_codec import default_models_dir

    return PcaCodec.load(Path(models_dir or default_models_dir()) / "pca10", box)


register("f32", lambda box, models: QuantisedCodec("<f4", box))
register("f16", lambda box, models: QuantisedCodec("<f2", box))
register("dct10", lambda box, models: DctCodec(box))
register("pca10", _pca_factory)
