"""The paper's six codecs as torch modules (section 3, DESIGN section 5); shapes in comments.

    python -m training.models      # prints each codec's parameter count and a round trip shape

Every model maps normalised plans (B, H, 2) to a latent (B, 10) and back. A scale-equivariant variant
(`Arch.scaled`, codec name `<name>-s`, issue 14) sends one more number, the plan's scale s = max |u| (the
box-normalised plan's largest entry), and runs the same network on the plan divided by s; the decoder's
output is multiplied by s. Its error shrinks with the plan, and the zero plan is rebuilt as zero exactly,
where a plain decoder rebuilds it with a fixed error that keeps the closed loop from converging. It is
trained on the relative error (`Codec.error`). The LSTM decoders are
autoregressive and rebuild the plan in reverse order: decoder step tau = 1..H emits u(H - tau), and
its output is the next step's input. Only the last encoder layer's state is sent; only the first
decoder layer starts from it, the others start at zero. `Arch` holds the constructor arguments, so a
model rebuilds from its manifest alone.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from training.config import NAMES, SCALED_SUFFIX

LATENT = 10
# Below this scale a plan is the zero plan: it is divided by SCALE_FLOOR instead (and rebuilt times s, about 0).
SCALE_FLOOR = 1e-30
ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU, "leaky_relu": nn.LeakyReLU, "identity": nn.Identity}
LSTM_DECODED = ("cell-lstm", "lstmp", "lstm-ffl", "lstm-fflh")
FIXED_HORIZON = ("shred", "ae")


@dataclass(frozen=True)
class Arch:
    """Constructor arguments of one codec (stored in its manifest)."""

    name: str
    layers: int = 2  # LSTM layers (encoder and decoder alike)
    activation: str = "tanh"  # FFL / FNN activation
    inner: int = 25  # SHRED: hidden layer next to the code; AE: encoder/decoder hidden sizes
    outer: int = 35  # SHRED: hidden layer next to the output
    horizon: int = 20  # fixed-horizon codecs only
    scaled: bool = False  # the scale-equivariant variant: s = max |u| is the latent's 11th number

    def __post_init__(self) -> None:
        if self.name not in NAMES:
            raise ValueError(f"unknown codec architecture {self.name!r}; known: {', '.join(NAMES)}")
        if not 1 <= self.layers <= 3:
            raise ValueError(f"layers must be 1..3, got {self.layers}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {self.activation!r}")

    @property
    def codec_name(self) -> str:
        """Returns the name the codec is served under: the architecture's, `-s` for the scaled variant."""
        return self.name + SCALED_SUFFIX if self.scaled else self.name

    @property
    def latent_size(self) -> int:
        """Returns the numbers sent per plan: the code, plus the scale for the scaled variant."""
        return LATENT + int(self.scaled)

    @property
    def hidden(self) -> int:
        """Returns the LSTM state size."""
        # Cell + output sent together: 8 + 2; one state sent alone: 10 (paper section 4).
        return 8 if self.name in ("lstmp", "lstm-ffl") else LATENT

    @property
    def proj(self) -> int:
        """Returns the projection size (LSTMP) or 0."""
        return 2 if self.name == "lstmp" else 0

    def to_dict(self) -> dict:
        """Returns the constructor arguments as a JSON-ready dict (`scaled` only for a scaled variant, so that a paper
        codec's constructor reads as it did before the variants existed)."""
        args = asdict(self)
        if not self.scaled:
            del args["scaled"]
        return args


class StackedCell(nn.Module):
    """A stack of LSTM cells run one step at a time (the decoder), optionally projected (LSTMP).

    Parameters use torch.nn.LSTM's layout and gate order (i, f, g, o), so the export reads them alike.
    """

    def __init__(self, input_size: int, hidden: int, layers: int, proj: int = 0):
        super().__init__()
        self.hidden, self.layers, self.proj = hidden, layers, proj
        rec = proj or hidden
        self.w_ih = nn.ParameterList()
        self.w_hh = nn.ParameterList()
        self.b = nn.ParameterList()
        self.w_hr = nn.ParameterList()
        k = hidden ** -0.5
        for layer in range(layers):
            size_in = input_size if layer == 0 else rec
            self.w_ih.append(nn.Parameter(torch.empty(4 * hidden, size_in).uniform_(-k, k)))  # (4n, in)
            self.w_hh.append(nn.Parameter(torch.empty(4 * hidden, rec).uniform_(-k, k)))  # (4n, rec)
            self.b.append(nn.Parameter(torch.empty(4 * hidden).uniform_(-k, k)))  # (4n,)
            if proj:
                self.w_hr.append(nn.Parameter(torch.empty(proj, hidden).uniform_(-k, k)))  # (p, n)

    def forward(self, x: torch.Tensor, h: list[torch.Tensor],
                c: list[torch.Tensor]) -> tuple[torch.Tensor, list[torch.Tensor], list[torch.Tensor]]:
        """Returns the top layer's output (B, rec) and the new states; x (B, in), h[l] (B, rec), c[l] (B, n)."""
        h, c = list(h), list(c)
        for layer in range(self.layers):
            gates = x @ self.w_ih[layer].T + h[layer] @ self.w_hh[layer].T + self.b[layer]  # (B, 4n)
            i, f, g, o = gates.chunk(4, dim=1)
            c[layer] = torch.sigmoid(f) * c[layer] + torch.sigmoid(i) * torch.tanh(g)
            out = torch.sigmoid(o) * torch.tanh(c[layer])  # (B, n)
            if self.proj:
                out = out @ self.w_hr[layer].T  # (B, p)
            h[layer] = x = out
        return x, h, c


def _fnn(sizes: list[int], activation: str) -> nn.Sequential:
    mods: list[nn.Module] = []
    for k, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        mods.append(nn.Linear(a, b))
        if k < len(sizes) - 2:
            mods.append(ACTIVATIONS[activation]())
    return nn.Sequential(*mods)


def parse_name(codec: str) -> tuple[str, bool]:
    """Returns (architecture, scaled) of a codec name: `shred` -> ("shred", False), `shred-s` -> ("shred", True)."""
    if codec.endswith(SCALED_SUFFIX) and codec[: -len(SCALED_SUFFIX)] in NAMES:
        return codec[: -len(SCALED_SUFFIX)], True
    return codec, False


def plan_scale(plans: torch.Tensor) -> torch.Tensor:
    """Returns each plan's scale s = max |u| over its steps and inputs (B, 1, 1) for plans (B, H, 2)."""
    return plans.abs().amax(dim=(1, 2), keepdim=True)


class Codec(nn.Module):
    """One of the six codecs: `encode` (B, H, 2) -> (B, 10), `decode` (B, 10), H -> (B, H, 2); scaled: 11 numbers."""

    def __init__(self, arch: Arch):
        super().__init__()
        self.arch = arch
        n, name = arch.hidden, arch.name
        if name == "ae":
            h2 = 2 * arch.horizon
            self.enc_fnn = _fnn([h2, arch.outer, arch.inner, LATENT], arch.activation)
            self.dec_fnn = _fnn([LATENT, arch.inner, arch.outer, h2], arch.activation)
            return
        self.encoder = nn.LSTM(2, n, arch.layers, batch_first=True, proj_size=arch.proj)
        if name == "shred":
            self.dec_fnn = _fnn([LATENT, arch.inner, arch.outer, 2 * arch.horizon], arch.activation)
            return
        self.decoder = StackedCell(2, n, arch.layers, arch.proj)
        if name == "cell-lstm":
            self.head = nn.Linear(n, 2)  # the decoder's output map h -> u (linear)
        elif name == "lstm-ffl":
            self.enc_ffl = nn.Linear(n, 2)  # FFL 8 -> 2 on the encoder's last h
            self.head = nn.Linear(n, 2)  # FFL 8 -> 2 on each decoder output
        elif name == "lstm-fflh":
            self.head = nn.Linear(n, 2)  # the one FFL 10 -> 2: initial input and every output

    def act(self, x: torch.Tensor) -> torch.Tensor:
        """Returns the FFL activation a(x) (paper: h_FFL = W a(h) + b)."""
        return ACTIVATIONS[self.arch.activation]()(x)

    def encode(self, plans: torch.Tensor) -> torch.Tensor:
        """Returns latents (B, 10), or (B, 11) with the scale last, for normalised plans (B, H, 2)."""
        if not self.arch.scaled:
            return self._encode(plans)
        s = plan_scale(plans)  # (B, 1, 1)
        return torch.cat([self._encode(plans / s.clamp_min(SCALE_FLOOR)), s.reshape(-1, 1)], dim=1)

    def decode(self, z: torch.Tensor, horizon: int) -> torch.Tensor:
        """Returns normalised plans (B, H, 2) from latents (B, 10), or (B, 11) with the scale last."""
        if not self.arch.scaled:
            return self._decode(z, horizon)
        return self._decode(z[:, :LATENT], horizon) * z[:, LATENT:].reshape(-1, 1, 1)

    def error(self, plans: torch.Tensor) -> torch.Tensor:
        """Returns the squared reconstruction error (B, H, 2) that training minimises: relative to each plan's scale
        for the scaled variant (every plan counts alike, the near-zero ones too), absolute otherwise."""
        diff = self(plans) - plans
        if self.arch.scaled:
            diff = diff / plan_scale(plans).clamp_min(SCALE_FLOOR)
        return diff ** 2

    def _encode(self, plans: torch.Tensor) -> torch.Tensor:
        name = self.arch.name
        if name == "ae":
            return self.enc_fnn(plans.reshape(len(plans), -1))
        _, (h, c) = self.encoder(plans)  # h (layers, B, rec), c (layers, B, n): keep the last layer
        h, c = h[-1], c[-1]
        if name in ("shred", "lstm-fflh"):
            return h  # (B, 10)
        if name == "cell-lstm":
            return c  # (B, 10)
        if name == "lstmp":
            return torch.cat([c, h], dim=1)  # (B, 8 + 2)
        return torch.cat([c, self.enc_ffl(self.act(h))], dim=1)  # lstm-ffl: (B, 8 + 2)

    def initial(self, z: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor], list[torch.Tensor]]:
        """Returns the decoder's first input u_0 (B, 2) and initial states from latents z (B, 10)."""
        a, n, rec = self.arch, self.arch.hidden, self.arch.proj or self.arch.hidden
        b = len(z)
        h = [z.new_zeros(b, rec) for _ in range(a.layers)]
        c = [z.new_zeros(b, n) for _ in range(a.layers)]
        if a.name == "cell-lstm":
            c[0], u0 = z, z.new_zeros(b, 2)
        elif a.name in ("lstmp", "lstm-ffl"):
            c[0], u0 = z[:, :n], z[:, n:]
        else:  # lstm-fflh
            h[0], u0 = z, self.head(self.act(z))
        return u0, h, c

    def output(self, top: torch.Tensor) -> torch.Tensor:
        """Returns the decoded input pair (B, 2) from the top decoder layer's output."""
        name = self.arch.name
        if name == "lstmp":
            return top  # the projected output is the input pair
        if name == "cell-lstm":
            return self.head(top)
        return self.head(self.act(top))

    def _decode(self, z: torch.Tensor, horizon: int) -> torch.Tensor:
        name = self.arch.name
        if name in FIXED_HORIZON:
            if horizon != self.arch.horizon:
                raise ValueError(f"{name} is trained for H = {self.arch.horizon}, got {horizon}")
            return self.dec_fnn(z).reshape(len(z), horizon, 2)
        u, h, c = self.initial(z)
        outs = []
        for _ in range(horizon):
            top, h, c = self.decoder(u, h, c)
            u = self.output(top)  # (B, 2): u(H - tau), fed back as the next input
            outs.append(u)
        return torch.stack(outs[::-1], dim=1)  # reverse order -> time order (B, H, 2)

    def forward(self, plans: torch.Tensor) -> torch.Tensor:
        """Returns the reconstruction (B, H, 2) of normalised plans (B, H, 2)."""
        return self.decode(self.encode(plans), plans.shape[1])


if __name__ == "__main__":
    for codec_name in NAMES:
        for scaled in (False, True):
            model = Codec(Arch(codec_name, scaled=scaled))
            x = torch.rand(3, 20, 2) * 2 - 1
            print(f"{model.arch.codec_name:12s} params={sum(p.numel() for p in model.parameters()):5d} "
                  f"latent={tuple(model.encode(x).shape)} plan={tuple(model(x).shape)}")


def anchor_zero(model: Codec) -> float:
    """Returns the RMS of the zero plan's reconstruction (normalised) before shifting the fixed-horizon decoder's
    last bias by it, so that the zero plan is rebuilt as zero (up to float32 rounding).

    Near the goal the plans shrink to zero, and a decoder that rebuilds the zero plan with a fixed error keeps the
    received plans that far off however small the sent ones are. Only SHRED and AE: their decoder ends in a linear
    layer, so the shift is exact and the graph stays the same; a recurrent decoder feeds its outputs back.
    """
    if model.arch.scaled:
        raise ValueError(f"{model.arch.codec_name}: a scaled codec rebuilds the zero plan as zero, no anchor needed")
    if model.arch.name not in FIXED_HORIZON:
        raise ValueError(f"{model.arch.name}: the zero anchor needs a fixed-horizon decoder (shred, ae)")
    last = [m for m in model.dec_fnn if isinstance(m, nn.Linear)][-1]
    zero = torch.zeros(1, model.arch.horizon, 2)
    with torch.no_grad():
        rebuilt = model.decode(model.encode(zero), model.arch.horizon).reshape(-1)
        last.bias -= rebuilt
    return float(rebuilt.pow(2).mean().sqrt())
