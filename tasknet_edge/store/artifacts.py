"""Writing artifacts safely and describing them: atomic files, hashes, manifests, checkpoints.

Every artifact is written to a temporary name in its final directory and renamed into place,
so a crash or a bad input never leaves a half-written file.  Checkpoints are loaded with
``weights_only=True``: a file someone hands us is data, never code.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import platform
import re
import shutil
import sys
import tempfile
import time
from collections.abc import Iterator
from importlib import metadata
from pathlib import Path
from typing import Any

from tasknet_edge.errors import UserError, one_line, reading

_VERSIONED = ("torch", "numpy", "tensorflow-cpu", "onnx", "onnxruntime", "ai-edge-litert", "onnx2tf",
              "efficientnet-pytorch", "tasknet-edge")


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _umask()


def check_output_dir(path: str | os.PathLike) -> Path:
    """Fail early, creating nothing, when ``path`` cannot become a writable directory."""
    p = Path(path).absolute()
    probe = p
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise UserError(f"output directory {str(path)!r} is not writable: {str(probe)!r} is not a directory")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise UserError(f"output directory {str(path)!r} is not writable: no write permission on {str(probe)!r}")
    return p


def ensure_writable_dir(path: str | os.PathLike) -> Path:
    """Create ``path`` if needed and prove we can write there (a clear error instead of a traceback later)."""
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=p, prefix=".probe-"):
            pass
    except OSError as e:
        raise UserError(f"output directory {str(p)!r} is not writable: {e.strerror or e}") from None
    return p


SCRATCH_SUFFIX = ".tmp"
STALE_LEGACY_SECONDS = 3600.0  # scratch names without a pid (older versions): removed once this old


def _scratch_prefix(final: Path) -> str:
    """``.<name>.<pid>-``: a scratch file or directory names the process that owns it."""
    return f".{final.name}.{os.getpid()}-"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


_SCRATCH = re.compile(r"\.(?P<name>.+)\.(?:(?P<pid>\d+)-)?[a-z0-9_]+\.tmp")


def clean_stale_scratch(directory: str | os.PathLike, legacy_name: str | None = None) -> list[Path]:
    """Remove the scratch in ``directory`` left by processes that died.

    A killed write (``kill -9``, power loss) leaves ``.<name>.<pid>-XXXX.tmp`` beside its target; the next
    write into that directory removes every one whose pid is gone, so nothing is left forever.  Scratch
    of older versions names no pid: that of ``legacy_name`` is removed once an hour old.  Returns what was
    removed."""
    removed: list[Path] = []
    try:
        candidates = list(Path(directory).glob(".*.tmp"))
    except OSError:
        return removed
    now = time.time()
    for p in candidates:
        m = _SCRATCH.fullmatch(p.name)
        if m is None:
            continue
        try:
            if m["pid"] is not None:
                if _pid_alive(int(m["pid"])):
                    continue
            elif m["name"] != legacy_name or now - p.lstat().st_mtime < STALE_LEGACY_SECONDS:
                continue
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
            removed.append(p)
        except OSError:
            continue
    return removed


@contextlib.contextmanager
def atomic_path(final: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``final``; rename it into place only if the block succeeds."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    clean_stale_scratch(final.parent, final.name)
    fd, tmp = tempfile.mkstemp(dir=final.parent, prefix=_scratch_prefix(final), suffix=SCRATCH_SUFFIX)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.chmod(tmp_path, 0o666 & ~_UMASK)  # mkstemp makes 0600; artifacts get the usual permissions
        os.replace(tmp_path, final)
    except BaseException as e:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        if isinstance(e, OSError) and e.filename in (None, str(tmp_path)):  # a write error names no file
            raise OSError(e.errno, e.strerror or str(e), str(final)) from None
        raise


@contextlib.contextmanager
def atomic_dir(final: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary directory beside ``final``; it replaces ``final`` only if the block succeeds.

    Scratch work that must not outlive the block belongs inside it (it then dies with it, even when a
    ``kill -9`` leaves it for :func:`clean_stale_scratch` of the next run)."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    clean_stale_scratch(final.parent, final.name)
    tmp = Path(tempfile.mkdtemp(dir=final.parent, prefix=_scratch_prefix(final), suffix=SCRATCH_SUFFIX))
    try:
        yield tmp
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def require_free_space(path: str | os.PathLike, need_bytes: int, what: str) -> None:
    """Refuse, before a long computation, to start one whose result cannot be saved under ``path``."""
    probe = Path(path).absolute()
    while not probe.exists():
        probe = probe.parent
    try:
        free = shutil.disk_usage(probe).free
    except OSError:
        return
    if free < need_bytes:
        raise UserError(f"{what}: only {free:,} bytes free under {str(probe)!r}, about {need_bytes:,} needed")


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    with atomic_path(path) as tmp:
        # allow_nan=False: a bare NaN is not JSON; a non-finite figure must be caught where it is made
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=False, default=_json_default, allow_nan=False) + "\n")
    return Path(path)


def write_text(path: str | os.PathLike, text: str) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def _json_default(o: Any) -> Any:
    if hasattr(o, "item"):
        return o.item()
    if hasattr(o, "tolist"):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def read_json(path: str | os.PathLike, what: str = "file") -> Any:
    p = Path(path)
    if not p.is_file():
        raise UserError(f"{what} {str(p)!r} does not exist")
    try:
        with reading(p, what):
            return json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
        raise UserError(one_line(f"{what} {str(p)!r} is not valid JSON: {e}")) from None


_JSON_TYPES: dict[type, str] = {dict: "an object", list: "a list", str: "a string", bool: "true or false",
                                int: "an integer", float: "a number", type(None): "null"}


def json_field(obj: Any, key: str, types: type | tuple[type, ...], where: str | os.PathLike,
               default: Any = ...) -> Any:
    """``obj[key]`` if it has one of ``types`` (int counts as a number; bool never does), else a UserError
    naming the file and the key.  Every field read from a file someone could have edited goes through here."""
    types = types if isinstance(types, tuple) else (types,)
    if not isinstance(obj, dict):
        raise UserError(f"{os.fspath(where)!r} does not hold a JSON object (it holds {_kind(obj)})")
    if key not in obj:
        if default is not ...:
            return default
        raise UserError(f"{os.fspath(where)!r} has no {key!r} field")
    v = obj[key]
    ok = any(isinstance(v, t) and not (isinstance(v, bool) and t in (int, float)) for t in types) or \
        (float in types and isinstance(v, int) and not isinstance(v, bool))
    if not ok:
        want = " or ".join(_JSON_TYPES.get(t, t.__name__) for t in types)
        raise UserError(one_line(f"{os.fspath(where)!r}: field {key!r} should be {want}, got {_kind(v)}"))
    return v


def _kind(v: Any) -> str:
    for t, name in _JSON_TYPES.items():
        if isinstance(v, t) and not (t is int and isinstance(v, bool)):
            return f"{name} ({one_line(repr(v), 40)})" if t not in (dict, list) else name
    return type(v).__name__


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def state_dict_sha256(module: Any) -> str:
    """A hash of a torch module's parameters and buffers, independent of file format."""
    h = hashlib.sha256()
    for name, t in sorted(module.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def versions() -> dict[str, str]:
    out = {"python": sys.version.split()[0], "platform": platform.platform()}
    for dist in _VERSIONED:
        with contextlib.suppress(metadata.PackageNotFoundError):
            out[dist] = metadata.version(dist)
    return out


def manifest(config: dict[str, Any], inputs: dict[str, str] | None = None) -> dict[str, Any]:
    """What produced an artifact: its config, the package versions, and the hashes of its inputs."""
    return {
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "config": config,
        "versions": versions(),
        "inputs": inputs or {},
    }


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any]) -> str:
    """Save tensors and plain values only, so that :func:`load_checkpoint` can refuse anything else.

    Serialised in memory first, so a full disk is an ordinary OSError naming the file (torch's own writer
    reports it as "unexpected pos"); returns the file's sha256, which the caller records."""
    import io

    import torch

    buf = io.BytesIO()
    torch.save(payload, buf)
    data = buf.getvalue()
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return sha256_bytes(data)


def load_checkpoint(path: str | os.PathLike, what: str = "checkpoint", sha256: str | None = None,
                    fix: str = "") -> dict[str, Any]:
    """Load a checkpoint as data (``weights_only=True``); a missing, corrupt or code-carrying file is a UserError.

    With ``sha256`` (the hash recorded when it was written) a file whose bytes changed is refused before
    torch reads a byte of it: flipped bytes inside a zip member load "fine" as absurd weights."""
    import pickle

    import torch

    p = Path(path)
    if not p.is_file():
        raise UserError(f"{what} {str(p)!r} does not exist")
    with reading(p, what):
        data = p.read_bytes()
    if sha256 is not None and sha256_bytes(data) != sha256:
        raise UserError(f"{what} {str(p)!r} does not match its recorded hash (sha256 {sha256[:12]}...): it is "
                        f"damaged or was replaced" + (f"; {fix}" if fix else ""))
    import io

    try:
        obj = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else "unpickling refused"
        raise UserError(f"{what} {str(p)!r} was refused: it is not a plain weights file ({first[:160]})") from None
    except Exception as e:  # zip/format errors come in many types
        raise UserError(one_line(f"{what} {str(p)!r} is corrupt or not a checkpoint: {type(e).__name__}: "
                                 f"{str(e)[:160]}")) from None
    if not isinstance(obj, dict):
        raise UserError(f"{what} {str(p)!r} does not hold a checkpoint dictionary")
    return obj
