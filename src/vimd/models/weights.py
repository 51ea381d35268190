"""Safe loading of local weight files into vimd modules.

Every checkpoint in vimd is a local file named in a config. Loading goes through three steps
that each fail loudly, naming the file:

1. :func:`load_weights_file` reads ``.safetensors`` with safetensors and everything else with
   ``torch.load(weights_only=True)`` (no arbitrary unpickling unless the caller opts in for a
   trusted file);
2. :func:`extract_state_dict` unwraps the layouts checkpoints come in (VI-Depth's
   ``{"optimizer", "model"}``, Lightning's ``{"state_dict": {"model.<key>": ...}}``, or a plain
   state dict) and :func:`strip_common_prefix` removes wrapper prefixes such as ``module.``;
3. :func:`load_state_dict_checked` compares key sets and shapes with the module before loading
   and reports every missing, unexpected and mis-shaped key at once.
"""

from __future__ import annotations

import io
import pickle
import pickletools
import re
import struct
import zipfile
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

StateDict = dict[str, torch.Tensor]

# How many offending keys an error message lists before it summarises the rest.
_MAX_LISTED = 12

# torch.save's legacy (pre-zip) format opens with this number pickled (torch.serialization).
_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C
# What torch's weights_only unpickler says when it meets an object it refuses (a class, a
# blocked module); any other unpickling error of a weights file is damage, not content.
_REFUSED_OBJECT = re.compile(r"GLOBAL \S+ (was not an allowed global|whose module \S+ is blocked)")


def _listing(keys: Iterable[str]) -> str:
    keys = sorted(keys)
    shown = ", ".join(keys[:_MAX_LISTED])
    more = f" (+{len(keys) - _MAX_LISTED} more)" if len(keys) > _MAX_LISTED else ""
    return f"[{shown}]{more}"


def resolve_weights_path(path: str | Path | None, what: str) -> Path:
    """Return ``path`` as an existing file or raise ``FileNotFoundError`` naming ``what``.

    ``what`` describes the file for the user ("DPT-Hybrid checkpoint ..."), so the message says
    which config key to set rather than only that some path is absent.
    """
    if path is None or str(path) == "":
        raise FileNotFoundError(f"no file given for the {what}")
    p = Path(path).expanduser()
    if not p.is_file():
        raise FileNotFoundError(
            f"{what}: file '{p}' does not exist. vimd never downloads weights; place the file "
            "there or point the config at it"
        )
    return p


def load_weights_file(
    path: str | Path, what: str = "checkpoint", allow_pickle: bool = False
) -> Any:
    """Read a weight file on the CPU.

    ``.safetensors`` files are read with safetensors; anything else with
    ``torch.load(map_location="cpu", weights_only=True)``. ``allow_pickle=True`` permits a full
    unpickle, which can run arbitrary code: only for files you trust (e.g. an old Lightning
    checkpoint with pickled hyper-parameters).
    """
    p = resolve_weights_path(path, what)
    if p.suffix == ".safetensors":
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        try:
            return load_file(str(p), device="cpu")
        except SafetensorError as err:
            raise _damaged(p, what, err) from None
    try:
        return torch.load(p, map_location="cpu", weights_only=not allow_pickle)
    except pickle.UnpicklingError as err:
        # Unpickling is advice only for a real torch archive whose objects were refused; random
        # bytes also fail inside torch's weights_only unpickler ("Weights only load failed"),
        # and those are a damaged file, never one to unpickle.
        if _whole_torch_archive(p) and _REFUSED_OBJECT.search(str(err)):
            raise RuntimeError(
                f"{what}: '{p}' holds objects other than tensors and plain containers, so "
                "torch.load(weights_only=True) refused it. If you trust the file, load it with "
                "allow_pickle=true (a full unpickle), or re-save only its state dict."
            ) from err
        raise _damaged(p, what, err) from None
    except (RuntimeError, EOFError, OSError, ValueError, IndexError, KeyError, struct.error) as err:
        # e.g. "PytorchStreamReader failed reading zip archive", or the unpickler's own errors
        # on a cut legacy file (an index past its stack or memo): torch names no file.
        raise _damaged(p, what, err) from None


def _torch_format(path: Path) -> str | None:
    """``"zip"`` or ``"legacy"`` when ``path`` starts like a torch.save file, else ``None``.

    The legacy format's first pickle (the magic number) is read opcode by opcode:
    ``pickletools.genops`` runs nothing, so this is safe on any file.
    """
    with path.open("rb") as f:
        head = f.read(64)
    if head.startswith(b"PK\x03\x04"):
        return "zip"
    try:
        for opcode, arg, _ in pickletools.genops(io.BytesIO(head)):
            if opcode.name in ("LONG1", "LONG4"):
                return "legacy" if arg == _LEGACY_MAGIC else None
            if opcode.name != "PROTO":
                return None
    except (ValueError, EOFError):  # not a pickle at all: random bytes, text, another format
        return None
    return None


def _whole_torch_archive(path: Path) -> bool:
    """Whether ``path`` is a complete torch.save file, so that what its unpickler refused is
    content and not damage: a zip with its directory, or a legacy file whose four pickles
    (magic, protocol, system info, the object) all end (parsed, never run)."""
    fmt = _torch_format(path)
    if fmt == "zip":
        return zipfile.is_zipfile(path)
    if fmt != "legacy":
        return False
    with path.open("rb") as f:
        try:
            for _ in range(4):
                for _op in pickletools.genops(f):
                    pass
        except (ValueError, EOFError):  # a pickle cut short
            return False
    return True


def _plain_pickle(path: Path) -> bool:
    """Whether ``path`` is one whole pickle of ``pickle.dump`` (parsed, never run): torch.load
    reads only torch.save's layouts, with or without unpickling."""
    with path.open("rb") as f:
        if f.read(1) != pickle.PROTO:
            return False
        f.seek(0)
        try:
            for _op in pickletools.genops(f):
                pass
        except (ValueError, EOFError):
            return False
    return _torch_format(path) is None


def _damaged(path: Path, what: str, err: BaseException) -> RuntimeError:
    size = path.stat().st_size if path.is_file() else 0
    if _plain_pickle(path):
        return RuntimeError(
            f"{what}: '{path}' ({size} bytes) is a plain pickle (pickle.dump), not a torch.save "
            "file, so torch.load cannot read it (with or without allow_pickle); re-save its "
            "state dict with torch.save, or as safetensors"
        )
    if path.suffix == ".safetensors":
        kind = "not a valid safetensors file"
    elif _torch_format(path) is not None:
        kind = "a torch archive that is truncated or corrupted"
    else:
        kind = (
            "neither a torch archive (zip or legacy torch.save format) nor a safetensors file: "
            "it is corrupted, truncated or not a weights file"
        )
    return RuntimeError(
        f"{what}: '{path}' ({size} bytes) cannot be read: it is {kind} "
        f"({type(err).__name__}); download or copy the file again (compare its size and "
        "checksum with the release)"
    )


def extract_state_dict(
    obj: Any, source: str = "checkpoint", lightning_prefix: str | None = "model."
) -> StateDict:
    """Unwrap a loaded checkpoint into a flat ``{key: tensor}`` state dict.

    Layouts, tried in this order (the VI-Depth loader's rules, docs/sml.md §9):

    (a) a dict with ``"optimizer"``: the weights are its ``"model"`` entry;
    (b) a dict with ``"state_dict"`` (Lightning): keep the keys that start with
        ``lightning_prefix`` with that prefix removed, drop the rest (``lightning_prefix=None``
        keeps every key unchanged);
    (c) otherwise the object itself is the state dict.
    """
    if not isinstance(obj, Mapping):
        raise TypeError(f"{source}: expected a dict of tensors, got {type(obj).__name__}")
    if "optimizer" in obj and "model" in obj:
        obj = obj["model"]
    elif "state_dict" in obj and isinstance(obj["state_dict"], Mapping):
        inner = obj["state_dict"]
        if lightning_prefix:
            obj = {
                k[len(lightning_prefix) :]: v
                for k, v in inner.items()
                if k.startswith(lightning_prefix)
            }
            if not obj:
                raise KeyError(
                    f"{source}: Lightning checkpoint has no keys starting with "
                    f"'{lightning_prefix}'; its keys are {_listing(inner)}"
                )
        else:
            obj = dict(inner)
    if not isinstance(obj, Mapping):
        raise TypeError(f"{source}: the weights entry is a {type(obj).__name__}, not a dict")
    bad = [k for k, v in obj.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise TypeError(f"{source}: entries that are not tensors: {_listing(map(str, bad))}")
    return dict(obj)


def strip_common_prefix(
    state_dict: Mapping[str, torch.Tensor], prefixes: Iterable[str]
) -> StateDict:
    """Remove each prefix in turn when *every* key starts with it.

    Only a prefix shared by all keys is a wrapper (``module.`` from DataParallel, ``model.``
    from a training module); a prefix on some keys only is part of the real names (e.g. DPT's
    ``pretrained.model.``) and is left alone.
    """
    out = dict(state_dict)
    for prefix in prefixes:
        if out and all(k.startswith(prefix) for k in out):
            out = {k[len(prefix) :]: v for k, v in out.items()}
    return out


def load_state_dict_checked(
    module: nn.Module,
    state_dict: Mapping[str, torch.Tensor],
    source: str = "checkpoint",
    optional_prefixes: Iterable[str] = (),
    optional_suffixes: Iterable[str] = (),
) -> None:
    """Load ``state_dict`` into ``module`` strictly, with one readable error for all problems.

    Keys of the module that start with one of ``optional_prefixes`` or end with one of
    ``optional_suffixes`` may be absent from the file (they keep their current values); every
    other key must be present with the module's shape, and the file may hold no extra keys.
    """
    own = module.state_dict()
    opt_p, opt_s = tuple(optional_prefixes), tuple(optional_suffixes)
    missing = [
        k for k in own if k not in state_dict and not (k.startswith(opt_p) or k.endswith(opt_s))
    ]
    unexpected = [k for k in state_dict if k not in own]
    shapes = [
        f"{k}: file {tuple(v.shape)} vs model {tuple(own[k].shape)}"
        for k, v in state_dict.items()
        if k in own and tuple(v.shape) != tuple(own[k].shape)
    ]
    if missing or unexpected or shapes:
        parts = [f"{source} does not match {type(module).__name__}"]
        if missing:
            parts.append(f"{len(missing)} missing keys {_listing(missing)}")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected keys {_listing(unexpected)}")
        if shapes:
            parts.append(f"{len(shapes)} shape mismatches [{'; '.join(shapes[:_MAX_LISTED])}]")
        raise RuntimeError("; ".join(parts))
    # Everything is checked above; strict=False only lets the optional keys keep their values.
    module.load_state_dict(dict(state_dict), strict=False)


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameter elements (shared parameters counted once)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


def parameter_megabytes(module: nn.Module) -> float:
    """Size of the parameters and buffers in MB (10^6 bytes) at their stored dtypes."""
    tensors = list(module.parameters()) + list(module.buffers())
    return sum(t.numel() * t.element_size() for t in tensors) / 1e6
