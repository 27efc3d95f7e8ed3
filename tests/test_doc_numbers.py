"""Every success count, rate and interval in the docs' tables is checked against the cells it reports.

A table in README.md, docs/*.md or docs/results/**/README.md that holds a success count (``k/n``) or a
percentage is preceded, since the table before it, by an HTML comment that says where its numbers
come from, which markdown does not render:

``<!-- numbers from PATH [PATH ...]`` (paths relative to the document; each row is the sweep
directory ``PATH/<row key>``, or PATH itself when it holds the cells) and optional lines

* ``rows: <first-column text> -> <directory>`` where the row key is not the first word of the row;
* ``key: <column>`` to take the row key from that column instead of the first;
* ``transpose`` for a table whose rows are grid values and whose columns are policies;
* ``pool: <column> -> all but <cell>`` for a pooled column no header rule below names;

closed by ``-->``; or ``<!-- numbers not checked: <why> -->`` for a table that quotes what no cell
file holds (the paper's numbers, timings, runs that were not published). A table with numbers and
neither is a failure, so a table cannot go unchecked silently.

A column is read from its header: a grid value (``-0.5``, ``eps = +0.1``) is that cell;
``|eps| <= 0.5``, ``0.2 <= |eps| <= 0.5`` (or ``|b|``) and ``all cells`` pool the cells in range
(over every PATH when there are several); ``in-distribution mean`` pools the cells inside the
sweep's training range (its ``red.json``'s delta); a header with ``RED`` holds each side's RED
(``neg / pos``, ``≥`` on a lower bound); in a schedule sweep the other columns are its cells in
order. In a cell, every ``k/n`` must be the counts, every ``[lo, hi]`` their Wilson 95% interval
and every other percentage their rate, to the precision written. A number in a column none of
these rules reads is a failure too.
"""

from __future__ import annotations

import csv
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from icadapt.metrics import wilson_interval
from icadapt.red import relative_extrapolation_distance

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "docs" / "results").glob("**/README.md"))]

COUNT = re.compile(r"(?<![\w./\-])(\d+)/(\d+)(?![\w/])")
INTERVAL = re.compile(r"\[(\d+(?:\.\d+)?)%?, (\d+(?:\.\d+)?)%?\]")
PERCENT = re.compile(r"(≥)?(?<![\w.])(\d+(?:\.\d+)?)%")
DIRECTIVE = re.compile(r"<!--\s*numbers\b(.*?)-->", re.DOTALL)
GRID_VALUE = re.compile(r"^(?:eps = )?([+\-−]?\d+(?:\.\d+)?)$")
RANGE = re.compile(r"^(?:(\d+(?:\.\d+)?) <= )?\|(?:eps|b)\| <= (\d+(?:\.\d+)?)$")
TOL = 1e-9


def has_numbers(text: str) -> bool:
    return bool(COUNT.search(text) or PERCENT.search(text))


def plain(text: str) -> str:
    return text.replace("**", "").replace("`", "").replace("\\|", "|").replace("\\", "").strip()


def split_row(line: str) -> list[str]:
    cells = re.split(r"(?<!\\)\|", line.strip())
    return [c.strip() for c in cells[1:-1]]


@dataclass
class Directive:
    checked: bool
    why: str = ""
    sources: list[str] = field(default_factory=list)
    rows: dict[str, str] = field(default_factory=dict)
    key: str | None = None
    transpose: bool = False
    pools: dict[str, str] = field(default_factory=dict)

    @classmethod
    def parse(cls, body: str) -> Directive:
        body = body.strip()
        if body.startswith("not checked"):
            why = body.removeprefix("not checked").strip(" :")
            if not why:
                raise ValueError("a table marked 'numbers not checked' must say why")
            return cls(False, why)
        first, *rest = body.splitlines()
        if not first.startswith("from "):
            raise ValueError(f"expected 'numbers from PATH ...' or 'numbers not checked: why', got {first!r}")
        d = cls(True, sources=first.removeprefix("from ").split())
        for line in (x.strip() for x in rest):
            if not line:
                continue
            if line == "transpose":
                d.transpose = True
            elif line.startswith("rows: "):
                label, _, path = line.removeprefix("rows: ").rpartition(" -> ")
                d.rows[plain(label)] = path.strip()
            elif line.startswith("key: "):
                d.key = line.removeprefix("key: ").strip()
            elif line.startswith("pool: "):
                column, _, spec = line.removeprefix("pool: ").rpartition(" -> ")
                d.pools[column.strip()] = spec.strip()
            else:
                raise ValueError(f"unknown line in a numbers directive: {line!r}")
        return d


@dataclass
class Table:
    line: int  # 1-based, of the header
    header: list[str]
    rows: list[list[str]]
    directive: Directive | None


def tables(text: str) -> list[Table]:
    """The markdown tables of ``text``, each with the directive written since the table before it."""
    lines = text.splitlines()
    found: list[Table] = []
    pending: Directive | None = None
    i = 0
    while i < len(lines):
        line = lines[i]
        if re.match(r"^<!--\s*numbers\b", line):
            end = i
            while "-->" not in lines[end]:
                end += 1
            m = DIRECTIVE.match("\n".join(lines[i:end + 1]))
            if m is None:
                raise ValueError(f"line {i + 1}: an unclosed numbers comment")
            pending = Directive.parse(m.group(1))
            i = end + 1
            continue
        if line.startswith("|") and i + 1 < len(lines) and re.match(r"^\|\s*:?-{3}", lines[i + 1]):
            start = i
            header = split_row(line)
            i += 2
            rows = []
            while i < len(lines) and lines[i].startswith("|"):
                rows.append(split_row(lines[i]))
                i += 1
            found.append(Table(start + 1, header, rows, pending))
            pending = None
            continue
        i += 1
    return found


@dataclass(frozen=True)
class Cell:
    label: str
    value: float | None
    successes: int
    episodes: int


def read_cells(sweep: Path) -> list[Cell]:
    with open(sweep / "cells.csv", newline="") as f:
        return [Cell(r["cell"], float(r["value"]) if r["value"] else None, int(r["successes"]), int(r["episodes"]))
                for r in csv.DictReader(f)]


def delta_of(sweep: Path) -> float | None:
    red = sweep / "red.json"
    return json.loads(red.read_text()).get("delta") if red.exists() else None


def close(shown: str, actual: float) -> bool:
    """``shown`` (a number as written) is ``actual`` rounded to the digits written."""
    decimals = len(shown.partition(".")[2])
    return abs(float(shown) - actual) <= 0.5 * 10 ** -decimals + TOL


def check_counts(text: str, k: int, n: int, where: str) -> tuple[list[str], int]:
    """Every number in ``text``, a table cell reporting ``k/n``; returns (errors, numbers checked)."""
    errors, checked = [], 0
    for m in COUNT.finditer(text):
        checked += 1
        if (int(m.group(1)), int(m.group(2))) != (k, n):
            errors.append(f"{where}: {m.group(0)} where the cells have {k}/{n}")
    rest = text
    lo, hi = wilson_interval(k, n)
    for m in INTERVAL.finditer(text):
        checked += 2
        if not (close(m.group(1), 100 * lo) and close(m.group(2), 100 * hi)):
            errors.append(f"{where}: {m.group(0)} where {k}/{n} has the Wilson interval "
                          f"[{100 * lo:.1f}%, {100 * hi:.1f}%]")
        rest = rest.replace(m.group(0), " ")
    for m in PERCENT.finditer(COUNT.sub(" ", rest)):
        checked += 1
        if m.group(1) or not close(m.group(2), 100 * k / n):
            errors.append(f"{where}: {m.group(0)} where {k}/{n} is {100 * k / n:.1f}%")
    return errors, checked


def check_red(text: str, sweep: Path, cells: list[Cell], where: str) -> tuple[list[str], int]:
    shown = PERCENT.findall(text)
    if not shown:
        return [], 0
    delta = delta_of(sweep)
    if delta is None or len(cells) != len(json.loads((sweep / "sweep.json").read_text())["cells"]):
        return [f"{where}: RED {text!r} for a sweep without a training range or not complete"], 0
    red = relative_extrapolation_distance([c.value for c in cells], [c.successes / c.episodes for c in cells], delta)
    sides = [red.negative, red.positive]
    if len(shown) != 2:
        return [f"{where}: expected 'neg / pos' RED, got {text!r}"], 0
    errors = [f"{where}: RED side {mark}{value}% where the cells give {'≥' if side.lower_bound else ''}"
              f"{100 * side.red:.1f}%" for (mark, value), side in zip(shown, sides)
              if bool(mark) != side.lower_bound or not close(value, 100 * side.red)]
    return errors, 2


def column_rule(header: str, directive: Directive) -> tuple[str, object]:
    h = plain(header)
    if h in directive.pools:
        return "pool-spec", directive.pools[h]
    if m := GRID_VALUE.match(h):
        return "value", float(m.group(1).replace("−", "-"))
    if m := RANGE.match(h):
        return "range", (float(m.group(1) or 0.0), float(m.group(2)))
    if h == "all cells":
        return "range", (0.0, math.inf)
    if h in ("in-distribution mean", "in distribution"):
        return "in-distribution", None
    if "RED" in h:
        return "red", None
    return "other", None


def check_table(table: Table, doc_dir: Path, where: str) -> tuple[list[str], int]:
    d = table.directive
    assert d is not None and d.checked
    header, rows = table.header, table.rows
    if d.transpose:
        grid = [header] + rows
        header = [grid[r][0] for r in range(len(grid))]
        header[0] = ""
        rows = [[grid[0][c]] + [grid[r][c] for r in range(1, len(grid))] for c in range(1, len(grid[0]))]
    key_col = header.index(d.key) if d.key is not None else 0
    rules = [column_rule(h, d) for h in header]
    errors, checked = [], 0
    for row in rows:
        label = plain(row[0])
        key = plain(row[key_col]) if d.key is not None else d.rows.get(label, label.split()[0].rstrip(","))
        here = f"{where}, row {label!r}"
        sweeps = []
        for source in d.sources:
            base = doc_dir / source
            sweep = base if (base / "cells.csv").exists() else base / key
            if not (sweep / "cells.csv").exists():
                errors.append(f"{here}: no cells.csv in {sweep.relative_to(ROOT)}")
                break
            sweeps.append(sweep)
        else:
            by_sweep = [(s, read_cells(s)) for s in sweeps]
            schedule_cols = [i for i, (kind, _) in enumerate(rules) if kind == "other" and i not in (0, key_col)]
            for i, text in enumerate(row):
                if i in (0, key_col) or not has_numbers(text):
                    continue
                kind, arg = rules[i]
                col = f"{here}, column {plain(header[i])!r}"
                if kind == "red":
                    if len(by_sweep) != 1:
                        errors.append(f"{col}: RED pooled over several sweeps")
                        continue
                    e, c = check_red(text, *by_sweep[0], col)
                    errors += e
                    checked += c
                    continue
                picked: list[Cell] = []
                for sweep, cells in by_sweep:
                    if kind == "value":
                        if len(by_sweep) != 1:
                            errors.append(f"{col}: one grid cell of several sweeps")
                        picked += [c for c in cells if c.value is not None and abs(c.value - arg) < TOL]
                    elif kind == "range":
                        lo, hi = arg
                        picked += [c for c in cells if c.value is not None and lo - TOL <= abs(c.value) <= hi + TOL]
                    elif kind == "in-distribution":
                        delta = delta_of(sweep)
                        if delta is None:
                            errors.append(f"{col}: {sweep.relative_to(ROOT)} has no training range (red.json)")
                        else:
                            picked += [c for c in cells if c.value is not None and abs(c.value) <= delta + TOL]
                    elif kind == "pool-spec":
                        spec = str(arg)
                        if not spec.startswith("all but "):
                            errors.append(f"{col}: pool spec must be 'all but <cell>', got {spec!r}")
                        picked += [c for c in cells if c.label != spec.removeprefix("all but ")]
                    elif kind == "other" and all(c.value is None for c in cells) and i in schedule_cols:
                        position = schedule_cols.index(i)
                        if len(schedule_cols) != len(cells):
                            errors.append(f"{col}: {len(schedule_cols)} schedule columns for {len(cells)} cells")
                        elif position < len(cells):
                            picked.append(cells[position])
                    else:
                        errors.append(f"{col}: numbers in a column no rule reads ({text!r})")
                        break
                if not picked:
                    if kind != "other":
                        errors.append(f"{col}: {text!r} but the cells have no such cell")
                    continue
                e, c = check_counts(text, sum(x.successes for x in picked), sum(x.episodes for x in picked), col)
                errors += e
                checked += c
    return errors, checked


def check_markdown(text: str, doc_dir: Path, name: str) -> tuple[list[str], int, int]:
    """(errors, numbers checked, tables marked not checked) for one document."""
    errors, checked, unchecked = [], 0, 0
    for table in tables(text):
        where = f"{name}:{table.line}"
        numbers = any(has_numbers(c) for row in table.rows for c in row[1:]) or any(
            has_numbers(c) for c in table.header[1:])
        if table.directive is None:
            if numbers:
                errors.append(f"{where}: a table with numbers but no <!-- numbers ... --> comment before it")
            continue
        if not table.directive.checked:
            unchecked += 1
            continue
        e, c = check_table(table, doc_dir, where)
        if not e and c == 0:
            e = [f"{where}: a table marked as checked whose numbers no rule read"]
        errors += e
        checked += c
    return errors, checked, unchecked


@pytest.mark.parametrize("doc", DOCS, ids=[str(d.relative_to(ROOT)) for d in DOCS])
def test_the_numbers_in_the_tables_are_the_cells(doc):
    errors, _, _ = check_markdown(doc.read_text(), doc.parent, str(doc.relative_to(ROOT)))
    assert not errors, "\n".join(errors)


def test_the_check_covers_the_published_tables():
    total = sum(check_markdown(d.read_text(), d.parent, d.name)[1] for d in DOCS)
    # Every result directory's README has at least one checked table; the count guards against a
    # rule that silently stops reading (the docs held 2091 checked numbers when this was written).
    assert total > 2000
    for readme in sorted((ROOT / "docs" / "results").glob("*/README.md")):
        assert check_markdown(readme.read_text(), readme.parent, readme.name)[1] > 0, readme


FIG3 = ROOT / "docs" / "results" / "fig3-libero-60"
FIG3_PP = ROOT / "docs" / "results" / "fig3-pick-place"


def only_errors(text: str, doc_dir: Path = FIG3) -> list[str]:
    return check_markdown(text, doc_dir, "mutated")[0]


@pytest.mark.parametrize(("old", "new"), [
    ("| **A-icadapt** | 0/20 | 0/20 | 6/20 |", "| **A-icadapt** | 0/20 | 0/20 | 7/20 |"),   # a cell's count
    ("**80/100 [71%, 87%]**", "**80/100 [72%, 87%]**"),                                        # an interval
    ("**80/100 [71%, 87%]**", "**81/100 [71%, 87%]**"),                                        # a pooled count
    ("| 63/100 [53%, 72%] |", "| 63/100 (64%) [53%, 72%] |"),                                  # a rate
])
def test_a_wrong_number_in_a_table_is_caught(old, new):
    text = (FIG3 / "README.md").read_text()
    assert text.count(old) == 1 and not only_errors(text)
    errors = only_errors(text.replace(old, new))
    assert len(errors) == 1, errors


def test_a_wrong_red_or_in_distribution_mean_is_caught():
    text = (FIG3_PP / "README.md").read_text()
    assert not only_errors(text, FIG3_PP)
    for old, new in (("**83% / 117%**", "**83% / 118%**"), ("**83% / 117%**", "**83% / ≥117%**"),
                     ("| **100%** |", "| **99%** |")):
        assert text.count(old) == 1
        assert len(only_errors(text.replace(old, new), FIG3_PP)) == 1, (old, new)


@pytest.mark.parametrize(("doc", "old", "new"), [
    # A schedule sweep's columns are its cells in order, and a pooled column names what it pools.
    ("timevarying-libero-60", "| 83/100 (83% [74%, 89%]) |", "| 83/100 (83% [74%, 90%]) |"),
    ("timevarying-pick-place", "| **20/20** | **19/20** | **20/20** |", "| **20/20** | **20/20** | **19/20** |"),
    # A transposed table: rows are grid values, columns policies.
    ("demo", "| +0.50 | 8/10 | 0/10 |", "| +0.50 | 9/10 | 0/10 |"),
    # Rows named by a directory column, and a row mapped to another directory.
    ("self-delusion", "| `paper-k1` | 0/20 | 1/20 |", "| `paper-k1` | 1/20 | 0/20 |"),
    ("fig3-libero-60", "| 67/100 [57%, 75%] |", "| 80/100 [71%, 87%] |"),
    # Pooled over several sweeps.
    ("fig5-pick-place", "| 294/540 (54%) [50%, 59%] |", "| 294/540 (55%) [50%, 59%] |"),
])
def test_a_wrong_number_is_caught_in_every_kind_of_table(doc, old, new):
    path = ROOT / "docs" / "results" / doc / "README.md"
    text = path.read_text()
    assert text.count(old) == 1 and not only_errors(text, path.parent)
    assert only_errors(text.replace(old, new), path.parent)


def test_a_table_without_its_source_is_caught_and_a_marked_one_needs_a_reason():
    table = "| policy | -0.5 |\n| --- | --- |\n| Z | 3/20 |\n"
    assert "no <!-- numbers" in only_errors("text\n\n" + table)[0]
    assert only_errors("<!-- numbers not checked: the paper's own numbers -->\n\n" + table) == []
    with pytest.raises(ValueError, match="must say why"):
        only_errors("<!-- numbers not checked -->\n\n" + table)
    # A directive names rows that exist: a row with no sweep behind it fails.
    assert "no cells.csv" in only_errors("<!-- numbers from sweeps/additive -->\n\n" + table)[0]
    # A number in a column no rule reads fails rather than passing unread.
    odd = "<!-- numbers from sweeps/additive -->\n\n| policy | notes |\n| --- | --- |\n| A | 3/20 |\n"
    assert "no rule reads" in only_errors(odd)[0]


# Prose cannot be matched to its cells mechanically, but a count written with its interval can be
# checked against itself: the interval must be the count's Wilson interval, and a rate beside it its rate.
WRITTEN = re.compile(r"(?<![\w./\-])(\d+)/(\d+)(?![\w/]),? (?:\((\d+(?:\.\d+)?)%\)? ?)?\(?\[(\d+(?:\.\d+)?)%?, "
                     r"(\d+(?:\.\d+)?)%?\]")


def interval_errors(text: str, name: str) -> tuple[list[str], int]:
    errors, checked = [], 0
    for m in WRITTEN.finditer(re.sub(r"\s+", " ", text)):
        k, n = int(m.group(1)), int(m.group(2))
        if not 0 <= k <= n or n == 0:
            errors.append(f"{name}: {m.group(0)!r} is not a count")
            continue
        lo, hi = wilson_interval(k, n)
        checked += 1
        if not (close(m.group(4), 100 * lo) and close(m.group(5), 100 * hi)):
            errors.append(f"{name}: {m.group(0)!r}: the Wilson interval of {k}/{n} is "
                          f"[{100 * lo:.1f}%, {100 * hi:.1f}%]")
        if m.group(3) and not close(m.group(3), 100 * k / n):
            errors.append(f"{name}: {m.group(0)!r}: {k}/{n} is {100 * k / n:.1f}%")
    return errors, checked


@pytest.mark.parametrize("doc", DOCS, ids=[str(d.relative_to(ROOT)) for d in DOCS])
def test_every_interval_written_beside_a_count_is_its_wilson_interval(doc):
    errors, _ = interval_errors(doc.read_text(), str(doc.relative_to(ROOT)))
    assert not errors, "\n".join(errors)


def test_a_wrong_interval_in_prose_is_caught():
    assert interval_errors("it scores 80/100 [71%, 87%] in distribution", "t") == ([], 1)
    assert len(interval_errors("it scores 80/100 [72%, 87%] in distribution", "t")[0]) == 1
    assert len(interval_errors("147/200 (75%) [67%, 79%]", "t")[0]) == 1  # the rate beside it
    assert len(interval_errors("and 17/20 (85% [64%, 96%])", "t")[0]) == 1


def _page_script(page: Path, name: str):
    """The module ``page/name.py``, imported with its directory on the path (its scripts import one another)."""
    import importlib.util
    import sys

    sys.path.insert(0, str(page))
    try:
        spec = importlib.util.spec_from_file_location(name, page / f"{name}.py")
        script = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(script)
    finally:
        sys.path.remove(str(page))
    return script


@pytest.mark.parametrize("results", [
    "uses_images.json", "dagger/uses_images.json", "dagger/uses_images_policies.json",
])
def test_the_pixel_pages_image_use_tables_are_the_ones_their_script_prints(results):
    """fig3-pick-place-pixels' tables of losses with own, shuffled and grey frames, against their JSON."""
    page = ROOT / "docs/results/fig3-pick-place-pixels"
    script = _page_script(page, "uses_images")
    table = script.table(json.loads((page / results).read_text()))
    assert table in (page / "README.md").read_text(), table


@pytest.mark.parametrize(("page", "name", "readme"), [
    ("gripper-pick-place/with-x-bias", "bounds", "gripper-pick-place"),
    ("gripper-pick-place/with-x-bias", "estimates", "gripper-pick-place"),
    ("gains-below-one", "bounds", "gains-below-one"),
])
def test_the_bound_tables_are_the_ones_their_scripts_print(page, name, readme):
    """The tables of policies played under other estimate bounds, against the JSON their scripts wrote."""
    results = ROOT / "docs/results"
    script = _page_script(results / page, name)
    table = script.table(json.loads((results / page / f"{name}.json").read_text()))
    assert table in (results / readme / "README.md").read_text(), table


def test_the_readout_tables_are_the_ones_their_script_prints():
    """gains-below-one's probe of the read-out in closed loop and on its calibration windows, against readout.json."""
    page = ROOT / "docs/results/gains-below-one"
    script = _page_script(page, "readout")
    results = json.loads((page / "readout.json").read_text())
    text = (page / "README.md").read_text()
    for table in (script.table(results["closed_loop"]), script.training_table(results["training_windows"])):
        assert table in text, table
