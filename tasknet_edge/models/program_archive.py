"""What a ``torch.export`` archive (``.pt2``) may hold before ``torch.export.load`` reads it.

``torch.export.load`` is not a data loader: it unpickles payloads marked ``use_pickle`` and custom or opaque
objects, falls back to an unrestricted ``torch.load`` for sample inputs that a weights-only load refuses,
evaluates every symbolic-shape expression with ``sympy.sympify`` (``eval``), ``exec``s the program's guard
code, and resolves node targets as any attribute of ``torch``.  So the archive is checked first, against
what ``torch.export.save`` writes for a plain network: tensors stored raw, ATen (and a few Python operator)
targets, shape expressions built from symbols, integers and arithmetic only, and no guard code beyond size
comparisons.  Anything else is refused with one :class:`UserError`; nothing in the file has run by then.
"""

from __future__ import annotations

import io
import json
import re
import zipfile
from pathlib import Path
from typing import Any

from tasknet_edge.errors import UserError, one_line

MAX_MEMBER_BYTES = 1 << 31  # a model.json or config above this is not a task network
MAX_JSON_BYTES = 256 << 20
# archive members (after the root folder) that torch.export.save writes for a plain network
MEMBERS = re.compile(r"(archive_format|archive_version|byteorder|\.data/version|\.data/serialization_id"
                     r"|models/\w+\.json|data/weights/\w+_weights_config\.json|data/weights/weight_\d+"
                     r"|data/constants/\w+_constants_config\.json|data/constants/tensor_\w+"
                     r"|data/sample_inputs/\w+\.pt|extra/[\w.-]+)")
TARGETS = re.compile(r"torch\.ops\.(aten|prims)\.\w+\.\w+|torch\.sym_(int|float|max|min|not|sqrt|ite|sum)"
                     r"|_operator\.(getitem|add|sub|mul|floordiv|truediv|mod|neg|pos|pow|eq|ne|lt|le|gt|ge|and_"
                     r"|or_|not_|abs|invert)|math\.(ceil|floor|trunc|sqrt)")
REFUSED_OPS = ("from_file",)  # ATen ops that read files named in the graph
# names a shape expression or a size guard may use (torch.utils._sympy.functions and sympy's own)
SYMPY_NAMES = frozenset(
    "Symbol Integer Rational Float positive integer True False oo Max Min Abs Mod FloorDiv ModularIndexing Where "
    "PythonMod CleanDiv CeilToInt FloorToInt CeilDiv TruncToFloat TruncToInt "
    "RoundToInt RoundDecimal ToFloat FloatTrueDiv IntTrueDiv IsNonOverlappingAndDenseIndicator Identity "
    "BitwiseFn_bitwise_and BitwiseFn_bitwise_or Eq Ne Ge Gt Le Lt And Or Not and or not L".split())
# no ``**`` and no power or shift functions: 9**9**9**9 would evaluate for ever
TOKEN = re.compile(r"\s+|\d{1,19}(\.\d{1,19}(e[-+]?\d{1,3})?)?|'[A-Za-z_]\w{0,63}'|[A-Za-z_]\w*|\.(size|stride)\(\)"
                   r"|//|==|!=|<=|>=|[-+*/%(),=<>\[\]]")
SYMBOL = re.compile(r"[a-z]{1,8}\d{1,9}")


def safe_expression(text: str) -> bool:
    """A symbolic-shape expression or guard made of symbols, known functions, numbers and arithmetic only:
    no attribute access, no strings beyond quoted names, no other names (so nothing ``eval`` could run)."""
    pos = 0
    while pos < len(text):
        m = TOKEN.match(text, pos)
        if m is None or m.end() == pos:
            return False
        tok = m.group()
        if (tok[0].isalpha() or tok[0] == "_") and tok not in SYMPY_NAMES and not SYMBOL.fullmatch(tok):
            return False
        if "__" in tok:
            return False
        pos = m.end()
    return len(text) <= 4096


def _walk(obj: Any, found: dict[str, list], depth: int = 0) -> None:
    if depth > 200:
        raise ValueError("nested more than 200 levels")
    if isinstance(obj, dict):
        for k, v in obj.items():
            if k in ("target", "expr_str") and isinstance(v, str):
                found[k].append(v)
            elif k == "custom_obj_values" and v:
                found["custom"].append(k)
            _walk(v, found, depth + 1)
    elif isinstance(obj, list):
        for v in obj:
            _walk(v, found, depth + 1)


def _payloads(z: zipfile.ZipFile, name: str, what: str) -> None:
    """A weights / constants config: every payload stored raw (never pickled), constants as tensors."""
    try:
        cfg = json.loads(z.read(name))
        entries = cfg["config"]
        assert isinstance(entries, dict)
    except Exception:
        raise UserError(f"{what}: {name} is not a payload table") from None
    for fqn, meta in entries.items():
        if not isinstance(meta, dict) or meta.get("use_pickle") is not False or not isinstance(
                meta.get("tensor_meta"), dict):
            raise UserError(one_line(f"{what} asks to unpickle {fqn!r} ({name}: use_pickle); a program's tensors "
                                     f"must be stored raw (torch.export.save of a plain network does)", 1000))
        path = str(meta.get("path_name", ""))
        if "constants" in name and not path.startswith("tensor_"):
            raise UserError(one_line(f"{what} holds a custom or opaque object {fqn!r} ({path}), which only "
                                     f"unpickling could read; a task network's constants are tensors", 1000))


def check_export_archive(path: Path, what: str) -> None:
    """Refuse a ``.pt2`` archive that would make ``torch.export.load`` or ``ep.module()`` run code from it."""
    import torch

    try:
        z = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as e:
        raise UserError(one_line(f"{what} is not a zip archive: {e}")) from None
    with z:
        infos = z.infolist()
        roots = {i.filename.split("/", 1)[0] for i in infos}
        if len(roots) != 1:
            raise UserError(f"{what}: a torch.export archive has one root folder, this one {len(roots)}")
        for i in infos:
            rel = i.filename.split("/", 1)[1] if "/" in i.filename else ""
            if i.is_dir():
                continue
            if not MEMBERS.fullmatch(rel):
                raise UserError(one_line(f"{what} holds {i.filename!r}, which torch.export.save does not write for "
                                         f"a network (pickled objects, compiled code or legacy weights are refused)",
                                         1000))
            limit = MAX_JSON_BYTES if rel.endswith(".json") else MAX_MEMBER_BYTES
            if i.file_size > limit:
                raise UserError(f"{what}: member {i.filename!r} is {i.file_size} bytes (at most {limit})")
        for i in infos:
            rel = i.filename.split("/", 1)[-1]
            if rel.endswith(("_weights_config.json", "_constants_config.json")):
                _payloads(z, i.filename, what)
            elif rel.startswith("data/sample_inputs/"):
                try:  # torch.export.load retries a refused weights-only load without the restriction
                    torch.load(io.BytesIO(z.read(i.filename)), weights_only=True)
                except Exception as e:
                    raise UserError(one_line(f"{what}: its sample inputs {i.filename!r} do not load as plain "
                                             f"tensors ({type(e).__name__}); only unpickling could read them",
                                             1000)) from None
            elif rel.startswith("models/"):
                _check_model(z.read(i.filename), i.filename, what)


def _check_model(raw: bytes, name: str, what: str) -> None:
    try:
        model = json.loads(raw)
        found: dict[str, list] = {"target": [], "expr_str": [], "custom": []}
        _walk(model, found)
    except (ValueError, RecursionError) as e:
        raise UserError(one_line(f"{what}: {name} is not a program description ({e})")) from None
    if not isinstance(model, dict):
        raise UserError(f"{what}: {name} is not a program description")
    if found["custom"]:
        raise UserError(f"{what}: {name} uses custom (scripted) objects, which only unpickling could read")
    for t in found["target"]:
        if not TARGETS.fullmatch(t) or any(f".{op}." in t for op in REFUSED_OPS):
            raise UserError(one_line(f"{what}: {name} calls {one_line(repr(t), 80)}; a program may call ATen "
                                     f"operators only", 1000))
    for e in found["expr_str"]:
        if not safe_expression(e):
            raise UserError(one_line(f"{what}: {name} has a shape expression that is not arithmetic on symbols "
                                     f"(torch.export.load would evaluate it as Python): {one_line(repr(e), 80)}",
                                     1000))
    for key in model.get("range_constraints") or {}:
        if not safe_expression(str(key)):
            raise UserError(one_line(f"{what}: {name} constrains {one_line(repr(key), 80)}, not a shape symbol", 1000))
    guards = model.get("guards_code") or []
    if not isinstance(guards, list) or not all(isinstance(g, str) and safe_expression(g) for g in guards):
        raise UserError(one_line(f"{what}: {name} carries guard code beyond size comparisons "
                                 f"({one_line(repr(guards), 80)}); ep.module() would execute it", 1000))
