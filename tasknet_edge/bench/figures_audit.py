"""Every measured figure the README and docs/*.md quote comes from a record under docs/figures/.

``python -m tasknet_edge.bench.figures_audit [ROOT]`` reads each page, takes out what is not a result
(commands and their options, version pins, dates, file names, cut and point names, loads, targets after
"at most" / "<=" and the like) and checks every remaining figure (percentages, points, "N x" ratios, bytes,
seconds, bit rates, messages per second, "N/M" counts, decimals of two or more places, every number of a
program's output) against the numbers of the records the page cites for it (in its paragraph, the one
before, or its section), JSON values and the numbers inside their formatted strings alike, at the rounding
the text uses (98.1% is 0.9812 or 98.12; 1.045 is 1.0449).  Figures that are definitions, not measurements,
are listed with a reason in ``docs/figures/definitions.txt``.  Prints each unmatched figure as FILE:LINE and
exits 1 when there is one (2 on unreadable records or definitions).
"""

from __future__ import annotations

import bisect
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tasknet_edge.bench.figures import BEGIN, END
from tasknet_edge.errors import UserError
from tasknet_edge.store.artifacts import read_json

RECORDS = Path("docs") / "figures"
DEFINITIONS = RECORDS / "definitions.txt"

_NUM = r"\d{1,3}(?:,\d{3})+(?:\.\d+)?|\d+(?:\.\d+)?"
# unit -> the factors a record's value may be multiplied by to read as the text's (a fraction as a percentage,
# bytes as KiB, seconds as ms, ...)
_UNITS: dict[str, tuple[float, ...]] = {
    "%": (1, 100), "pt": (1, 100),
    "B": (1,), "bytes": (1,), "KiB": (1, 1 / 1024), "MiB": (1, 1 / 2**20), "GiB": (1, 1 / 2**30),
    "kB": (1, 1e-3), "MB": (1, 1e-6), "GB": (1, 1e-9),
    "ms": (1, 1e3), "s": (1, 1e-3), "CPU s": (1,), "seconds": (1,), "CPU seconds": (1,),
    "minutes": (1, 1 / 60), "min": (1, 1 / 60),
    "bit/s": (1,), "kbit/s": (1, 1e-3), "Mbit/s": (1, 1e-6), "msg/s": (1,), "units": (1,), "x": (1,),
}
_BARE = (1, 100, 0.01)  # a decimal without a unit: a fraction, or a fraction as a percentage
# a record cited by a page: docs/figures/NAME.json, NAME.json or `NAME`
_CITE = re.compile(r"(\w+)\.json\b|`(\w+)`")
_HASH = re.compile(r"\b[0-9a-f]{12,}\b")  # a sha256 or its prefix
_UNIT_RE = "|".join(re.escape(u) for u in sorted(set(_UNITS) - {"x"}, key=len, reverse=True))
# a figure: a number, or a list / range of them ("86.5 / 81.2 / 94.0%", "113-117 s"; a dash between spaces
# separates a table's columns), then its unit if any
_FIGURE = re.compile(rf"(?<![\w.,/^*+-])(?:[+-])?(?P<nums>(?:{_NUM})(?:\s*/\s*(?:{_NUM})|[-–](?:{_NUM}))*)"
                     rf"(?:\s?(?P<unit>{_UNIT_RE})(?![\w/])|(?P<ratio>x(?![\w/])| x (?=the |lower|fewer|faster|higher))"
                     rf"|(?![\w]|\.\d|/s|,\d))")
# what is taken out of a line before figures are read: options with their values, version pins and
# versions, dates, links' targets, file names, Z/lambda/seed settings, loads, limits and targets
_DROP = [re.compile(p) for p in (
    r"\]\([^)]*\)",                                          # a link's target
    r"\b1\s?/\s?\d+\b",                                     # a fraction 1/N: a scale, not a count
    r"--[a-z][\w-]*(?:[ =](?!-)[^\s,;)`]+)?",                # an option and its value
    r"==\S+|\b\d+\.\d+\.\d+\b|\b\d{4}-\d{2}-\d{2}\b",        # pins, versions, dates
    r"\b(?:Python|compiler|edgetpu_compiler|tflite-runtime|numpy|torch|version)\s+\(?\d+(?:\.\d+)?",
    r"[\w./-]*[A-Za-z_][\w-]*\.(?:json|md|py|png|txt|csv|toml|pt2?|tflite|onnx)\b",  # file names
    r"\b(?:Z|T|n|m|lambda|lam|seed|seeds|dropout|eta|temperature|rate weight|rate|W|N)\s?=?\s?\d[\d.,]*(?:\s?(?:/|,|and)\s?\d[\d.,]*)*",
    r"\bload(?: average of)?\s+\d[\d.]*(?:\s?[-–]\s?\d[\d.]*)?",
    rf"(?:<=|>=|<|>|\bat most|\bat least|\bup to|\bwithin|\bevery|\bover|\bbelow|\babove|\bunder)\s+(?:{_NUM})(?:\s?[-–]\s?(?:{_NUM}))?",
)]


@dataclass(frozen=True)
class Figure:
    path: str
    line: int
    text: str      # as quoted, e.g. "98.1%" or "113-117 s"
    value: float   # one number of it
    decimals: int
    unit: str
    scope: frozenset[str] = frozenset()  # the records its page cites for it

    def __str__(self) -> str:
        return f"{self.path}:{self.line}: {self.text}"


def record_values(records_dir: Path) -> dict[str, list[float]]:
    """Every number in each record of ``records_dir``, sorted, by record name: its JSON numbers and the
    numbers in its strings (a record's own formatted figures), but not the digits of hashes, of its date or
    of the package versions and machine it ran on, which measure nothing."""

    def walk(v: Any, out: list[float]) -> None:
        if isinstance(v, bool) or v is None:
            return
        if isinstance(v, (int, float)):
            out.append(abs(float(v)))
        elif isinstance(v, str):
            out.extend(float(n.replace(",", "")) for n in re.findall(_NUM, _HASH.sub(" ", v)))
        elif isinstance(v, dict):
            for k, x in v.items():
                if k not in ("versions", "machine", "measured"):
                    walk(k, out)
                    walk(x, out)
        elif isinstance(v, list):
            for x in v:
                walk(x, out)

    found: dict[str, list[float]] = {}
    for p in sorted(records_dir.glob("*.json")):
        walk(read_json(p, "figures record"), found.setdefault(p.stem, []))
    return {name: sorted(v) for name, v in found.items()}


def recorded(fig: Figure, values: dict[str, list[float]]) -> bool:
    """Whether a record the figure's page cites for it holds a value that, scaled as the unit allows,
    rounds to the figure at the text's decimals (a figure whose paragraph and section cite no record is
    not recorded: with every record's numbers to choose from, almost any integer would be)."""
    tol = 0.5 * 10 ** -fig.decimals + 1e-9 * abs(fig.value)
    for name in fig.scope:
        for f in _UNITS.get(fig.unit, _BARE):
            lo, hi = (fig.value - tol) / f, (fig.value + tol) / f
            vals = values[name]
            i = bisect.bisect_left(vals, lo)
            if i < len(vals) and vals[i] <= hi:
                return True
    return False


def _code_span(span: str) -> str:
    """An inline code span's text that may quote output (`... valid accuracy 0.9911`); commands, options,
    paths and identifiers say nothing measured."""
    if " " not in span or re.match(r"(tasknet|python|make|pip|dask|kubectl|openssl|--|\w+\s?=)", span):
        return " "
    return span


def _figures_in(line: str, every: bool = False) -> list[tuple[str, float, int, str]]:
    """(text, value, decimals, unit) of each figure on one line: a number with a unit, a list of numbers
    ("15/15", "174 / 183 / 115"), or a decimal of two or more places; ``every`` number on a line of a
    program's output (its table's columns name the units)."""
    text = re.sub(r"`([^`]*)`", lambda m: f" {_code_span(m.group(1))} ", line)
    for pat in _DROP:
        text = pat.sub(" ", text)
    out = []
    for m in _FIGURE.finditer(text):
        nums = re.findall(_NUM, m.group("nums"))
        unit = m.group("unit") or ("x" if m.group("ratio") else "")
        listed = len(nums) > 1 and "/" in m.group("nums")
        for n in nums:
            decimals = len(n.split(".")[1]) if "." in n else 0
            if unit or listed or decimals >= 2 or every:
                out.append((m.group(0).strip(), float(n.replace(",", "")), decimals, unit))
    return out


def _blocks(lines: list[str]) -> list[tuple[int, int, str]]:
    """(section, paragraph, kind) for each line, kind "prose", "output" (a fenced block without a language:
    a program's output) or "" (not checked: a fenced block with a language, commands or configs, and the
    tables ``make figures`` generates); sections start at headings, paragraphs at blank lines and fences."""
    out, section, para, fence, generated, fresh = [], 0, 0, None, False, True
    for line in lines:
        s = line.strip()
        if s.startswith("```"):
            opening = fence is None
            fence = s[3:].strip() if opening else None
            para += opening  # a block is a paragraph of its own; what follows it starts the next
            fresh = not opening
            out.append((section, para, ""))
            continue
        if fence is None and not s:
            fresh = True
            out.append((section, para, ""))
            continue
        if fence is None and (fresh or s.startswith("#")):
            para, fresh = para + 1, False
        if fence is None and s.startswith("#"):
            section += 1
        generated = (generated or s == BEGIN) and s != END
        skip = bool(fence) or generated or s.startswith("<!--") or (
            fence == "" and s.startswith("$ "))
        out.append((section, para, "" if skip else "output" if fence == "" else "prose"))
    return out


def page_figures(path: Path, rel: str, names: set[str]) -> list[Figure]:
    """The figures one Markdown page quotes, each with the records it may come from: those its paragraph
    cites, else the paragraph before it, else its section."""
    lines = path.read_text().splitlines()
    blocks = _blocks(lines)
    cites: dict[tuple[str, int], set[str]] = {}
    for line, (section, para, _) in zip(lines, blocks, strict=True):
        found = {a or b for a, b in _CITE.findall(line)} & names
        for key in (("p", para), ("s", section)):
            cites.setdefault(key, set()).update(found)
    out = []
    for number, (line, (section, para, kind)) in enumerate(zip(lines, blocks, strict=True), 1):
        if not kind:
            continue
        scope = cites[("p", para)] or cites.get(("p", para - 1)) or cites[("s", section)] or set()
        out.extend(Figure(rel, number, t, v, d, u, frozenset(scope)) for t, v, d, u in _figures_in(line, kind == "output"))
    return out


def definitions(path: Path) -> list[tuple[str, str]]:
    """The allow-list: ``PAGE | PHRASE | REASON`` lines (``#`` comments); a figure inside PHRASE on PAGE is
    a definition, not a measurement."""
    out = []
    for raw in path.read_text().splitlines() if path.exists() else ():
        if raw.strip() and not raw.lstrip().startswith("#"):
            parts = [p.strip() for p in raw.split("|")]
            if len(parts) != 3 or not all(parts):
                raise UserError(f"{path}: {raw!r} is not 'PAGE | PHRASE | REASON'")
            out.append((parts[0], parts[1]))
    return out


def pages(root: Path) -> list[Path]:
    return [root / "README.md", *sorted((root / "docs").glob("*.md"))]


def unmatched(root: str | Path = ".") -> tuple[list[Figure], int]:
    """The figures of README.md and docs/*.md under ``root`` that no record holds, and how many were read."""
    root = Path(root)
    values = record_values(root / RECORDS)
    allowed = definitions(root / DEFINITIONS)
    lines: dict[str, list[str]] = {}
    figs = []
    for p in pages(root):
        rel = p.relative_to(root).as_posix()
        lines[rel] = p.read_text().splitlines()
        figs.extend(page_figures(p, rel, set(values)))

    def defined(f: Figure) -> bool:
        line = lines[f.path][f.line - 1]
        return any(page == f.path and phrase in line and f.text in phrase for page, phrase in allowed)

    return [f for f in figs if not defined(f) and not recorded(f, values)], len(figs)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    root = Path(args[0] if args else ".")
    if not (root / "README.md").is_file() or not (root / RECORDS).is_dir():
        print(f"error: {str(root)!r} is no repository root (README.md and {RECORDS}/ expected)", file=sys.stderr)
        return 2
    try:
        missing, total = unmatched(root)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    shown = {}  # a range or list is one line of output, whichever of its numbers failed
    for f in missing:
        shown.setdefault((f.path, f.line, f.text), f)
    for f in shown.values():
        where = ", ".join(sorted(f.scope)) if f.scope else "no record cited in its paragraph or section"
        print(f"{f}  (not in: {where})")
    print(f"{total} figures read, {len(shown)} in no record", file=sys.stderr)
    return 1 if missing else 0


if __name__ == "__main__":
    sys.exit(main())
