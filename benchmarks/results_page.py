"""``docs/results.md``: the current figures, each section written by the benchmark that measures it.

A section lies between ``<!-- results:NAME begin -->`` and ``<!-- results:NAME end -->``; a
benchmark replaces its own section and leaves the others as they are, so the accuracy and speed
benchmarks (``bench_accuracy.py``, ``bench_models.py``) can run at different times. The page is
written whole or not at all (:func:`vimd.files.atomic_write_text`).

Every section starts with its :class:`Stamp`: the commit the figures were measured at (``-dirty``
when the tree had uncommitted changes), the UTC date and the machine (CPU model, cores, torch
version). A benchmark records the stamp in its output folder when it measures, so writing the
page later from that folder (``--write-results <out>``) keeps the measurement's stamp, not the
time of writing.
"""

from __future__ import annotations

import dataclasses
import datetime
import importlib.metadata
import json
import os
import platform
import re
import subprocess
from collections.abc import Container, Sequence
from pathlib import Path

from vimd.files import atomic_write_text

REPO = Path(__file__).resolve().parents[1]
PAGE = REPO / "docs" / "results.md"
# The sections of a new page, in page order.
SECTIONS = ("accuracy", "speed")
HEADER = """# Results

The current accuracy and speed of the shipped models. Each section is written by the benchmark
that measures it and says which commit, date and machine its figures come from; do not edit them
by hand, rerun the benchmark (the README's "Benchmarks" lists the commands). How the figures got
here, run by run, is in the dated reports of [`docs/notes/`](notes/README.md).
"""


@dataclasses.dataclass(frozen=True)
class Stamp:
    """Where a section's figures come from."""

    commit: str
    date: str  # UTC, YYYY-MM-DD
    machine: str
    command: str = ""
    # Where figures measured before this writer existed were copied from (they name the
    # commit that reported them, not one this writer ran at).
    carried_from: str = ""

    @classmethod
    def now(cls, command: str = "", repo: Path = REPO) -> Stamp:
        """The stamp of a measurement starting now in ``repo``."""
        date = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d")
        return cls(git_commit(repo), date, machine(), command)

    def text(self) -> str:
        run = f" with `{self.command}`" if self.command else ""
        if self.carried_from:
            return (
                f"Carried over, not re-measured: {self.carried_from}, reported in commit "
                f"`{self.commit}` on {self.date} (UTC), measured on {self.machine}{run}. The "
                "next run of the benchmark overwrites this section."
            )
        return f"Measured at commit `{self.commit}` on {self.date} (UTC), {self.machine}{run}."

    def save(self, path: Path) -> Path:
        return atomic_write_text(path, json.dumps(dataclasses.asdict(self), indent=1) + "\n")

    @classmethod
    def load(cls, path: Path) -> Stamp:
        """The stamp saved with a benchmark's output; an unknown one if none was saved."""
        if not path.is_file():
            return cls("unrecorded", "unrecorded", "unrecorded machine")
        return cls(**json.loads(path.read_text()))


def git_commit(repo: Path = REPO) -> str:
    """``git rev-parse --short HEAD``, with ``-dirty`` when tracked files have changed."""

    def git(*args: str) -> str:
        proc = subprocess.run(["git", *args], cwd=repo, capture_output=True, text=True)
        return proc.stdout.strip() if proc.returncode == 0 else ""

    head = git("rev-parse", "--short", "HEAD") or "unknown"
    dirty = git("status", "--porcelain", "--untracked-files=no")
    return f"{head}-dirty" if dirty else head


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux, else the platform's word for it)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def machine() -> str:
    """CPU model, cores and torch version, e.g. ``AMD EPYC (2 cores), torch 2.14.1``."""
    try:
        torch_version = importlib.metadata.version("torch")
    except importlib.metadata.PackageNotFoundError:
        torch_version = "not installed"
    return f"{cpu_model()} ({os.cpu_count()} cores), torch {torch_version}"


def _markers(name: str) -> tuple[str, str]:
    return f"<!-- results:{name} begin -->", f"<!-- results:{name} end -->"


def replace_section(page: str, name: str, body: str) -> str:
    """``page`` with section ``name`` set to ``body``; a missing section is added in
    :data:`SECTIONS` order (after the sections that precede it)."""
    begin, end = _markers(name)
    block = f"{begin}\n{body.strip()}\n{end}"
    pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.DOTALL)
    if pattern.search(page):
        return pattern.sub(lambda _: block, page, count=1)
    later = SECTIONS[SECTIONS.index(name) + 1 :] if name in SECTIONS else ()
    for other in later:
        other_begin = _markers(other)[0]
        if other_begin in page:
            head, tail = page.split(other_begin, 1)
            return f"{head}{block}\n\n{other_begin}{tail}"
    return f"{page.rstrip()}\n\n{block}\n"


def read_section(page: str, name: str) -> str:
    """The body of section ``name`` of ``page`` (raises KeyError when it has none)."""
    begin, end = _markers(name)
    if begin not in page:
        raise KeyError(name)
    return page.split(begin, 1)[1].split(end, 1)[0].strip()


def write_section(name: str, body: str, page: Path = PAGE) -> Path:
    """Replace section ``name`` of ``page`` (created with :data:`HEADER` if missing) with
    ``body``, atomically."""
    text = page.read_text() if page.is_file() else HEADER
    return atomic_write_text(page, replace_section(text, name, body).rstrip() + "\n")


def markdown_table(
    header: Sequence[str], rows: Sequence[Sequence[str]], numeric: Container[int]
) -> str:
    """A markdown table whose ``numeric`` columns (indices) are right-aligned."""
    align = ["---:" if i in numeric else "---" for i in range(len(header))]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(align) + "|"]
    lines += ["| " + " | ".join(cells) + " |" for cells in rows]
    return "\n".join(lines)


def parse_table(text: str) -> list[dict[str, str]]:
    """The rows of the first markdown table in ``text`` as ``{column: cell}``."""
    lines: list[str] = []
    for raw in text.splitlines():
        line = raw.strip()
        if line.startswith("|"):
            lines.append(line)
        elif lines:
            break
    if len(lines) < 2:
        return []

    def cells(line: str) -> list[str]:
        return [c.strip() for c in line.strip("|").split("|")]

    header = cells(lines[0])
    return [dict(zip(header, cells(line), strict=True)) for line in lines[2:]]
