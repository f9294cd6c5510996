"""Where an agent's codec comes from: the codec server's bundle, else the local models/, verified by the swarm's key.

    dmpc agent --agent-id 0 --agents 3 --codec shred@2 --codec-public-key secrets/codec-signing.pub

`load_codec` at start (a refused bundle is counted in dmpc_codec_bundles_refused_total; with none left the agent
cannot run: `CodecRefused`), `fetch_codec` again at a run boundary when the codec server announced a newer
version, `unfit` for a codec this agent's horizon or the plan message cannot carry.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import zenoh

from dmpc.codec import Codec, CodecError, make_codec
from dmpc.formation import InputBox
from dmpc.onnx_codec import default_models_dir
from schemas import keys
from schemas.codec import SIGNATURE_FILE, BundleError, manifest_version, unpack_bundle, verify_manifest
from schemas.messages import MAX_PAYLOAD_BYTES
from services.agent import telemetry as tm
from services.agent.config import AgentConfig


class CodecRefused(Exception):
    """No codec bundle signed by the swarm's key: the agent cannot run (exit code 2)."""


def codec_version(codec: Codec) -> int:
    """Returns the version of a codec's bundle (1 for bundles from before versions and codecs without a bundle)."""
    return manifest_version(getattr(codec, "manifest", None) or {})


def unfit(codec: Codec, horizon: int) -> str | None:
    """Returns why an agent of horizon H cannot run the codec, or None when it can."""
    if not codec.supports(horizon):
        return f"codec {codec.name} does not support horizon {horizon}"
    if codec.latent_size(horizon) * codec.latent_dtype.itemsize > MAX_PAYLOAD_BYTES:
        return f"codec {codec.name}'s latent at horizon {horizon} exceeds a plan message"
    return None


def load_codec(config: AgentConfig, session: zenoh.Session, log) -> Codec:
    """Returns the codec: the bundle from dmpc/<swarm>/codec/<name>[@<version>] if served, else the local models/.

    With --codec-public-key, a bundle (served or local) must carry the swarm's signature of its manifest;
    a refused one is counted (dmpc_codec_bundles_refused_total) and logged, and with none left CodecRefused.
    A pinned version (`--codec shred@2`) is taken from the codec server or from a local bundle of that version."""
    name, pinned = keys.codec_ref(config.codec)
    local = Path(config.models) if config.models else None
    public_key = config.codec_public_key.read_bytes() if config.codec_public_key else None
    ids = (config.swarm, name, str(config.agent_id))
    if name != "none" and config.codec_query_timeout_s > 0:
        try:
            fetched = fetch_codec(session, config.swarm, name, pinned, config.codec_query_timeout_s, public_key)
            if fetched is not None:
                log.info("codec %s@%d fetched from %s%s", name, codec_version(fetched),
                         keys.codec_key(config.swarm, name, pinned), ", signature verified" if public_key else "")
                return fetched
        except BundleError as err:
            tm.CODEC_BUNDLES_REFUSED.labels(*ids, "served").inc()
            log.warning("codec %s from the queryable refused (%s); trying local models", config.codec, err)
        except (CodecError, ImportError, ValueError, OSError) as err:
            log.warning("codec %s from the queryable unusable (%s); using local models", config.codec, err)
    folder = (local or default_models_dir()) / name
    if public_key is not None and (folder / "manifest.json").exists():  # a learned codec's files: check them
        sig = folder / SIGNATURE_FILE
        try:
            verify_manifest((folder / "manifest.json").read_text(), sig.read_bytes() if sig.exists() else b"", public_key)
        except BundleError as err:
            tm.CODEC_BUNDLES_REFUSED.labels(*ids, "local").inc()
            raise CodecRefused(f"codec {config.codec}: local bundle {folder} refused ({err}); sign it with "
                               "`dmpc secure sign-codecs` or serve a signed one") from None
    elif public_key is None and (folder / "manifest.json").exists():
        log.warning("codec %s: bundle signatures not checked (no --codec-public-key)", name)
    codec = make_codec(name, InputBox(), local)
    if pinned is not None and codec_version(codec) != pinned:
        raise CodecError(f"codec {config.codec}: not served, and the local bundle is version {codec_version(codec)}")
    return codec


def fetch_codec(session: zenoh.Session, swarm: str, name: str, version: int | None, timeout_s: float,
                public_key: bytes | None) -> Codec | None:
    """Returns the codec of the first bundle the codec server answers codec/<name>[@<version>] with (verified,
    given the key; of that version, when asked for one), or None when nothing answers."""
    for reply in session.get(keys.codec_key(swarm, name, version), timeout=timeout_s):
        if reply.ok is None:
            continue
        # The sessions read the files as they load: the folder goes once the codec is made (each version fetched
        # used to leave one in the temporary folder, a tmpfs in many containers: found by issue 28's soak).
        with tempfile.TemporaryDirectory(prefix="dmpc-codec-") as folder:
            root = Path(folder)
            (root / name).mkdir()
            served = manifest_version(unpack_bundle(reply.ok.payload.to_bytes(), root / name, public_key))
            if version is not None and served != version:
                raise BundleError(f"asked for {name}@{version}, the server answered version {served}")
            return make_codec(name, InputBox(), root)
    return None
