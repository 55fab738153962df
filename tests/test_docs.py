"""The docs: the site builds strictly, README's links resolve, quoted figures match their commands.

A figure the README or ``docs/`` quotes from ``fa plan ... --dry-run`` follows a marker that names
the command, and the test runs that command and compares:

- ``<!-- output of: fa plan SPEC ... --dry-run -->`` before an indented block of the command's
  table: every row (phase, would add, already planned, CPU-hours) must equal the command's rows;
- ``<!-- figures from: fa plan SPEC ... --dry-run -->`` before a paragraph: every "N jobs" in it
  must be the command's total of jobs, and every "X CPU-hours" its total of CPU-hours.

The commands run against a database that does not exist, so they use the plan-time rates, as a
user's first dry run does.

A figure quoted from a file a command writes (the committed report) follows
``<!-- figures from: PATH -->``: every decimal number in the paragraph must stand in that file,
and every "N supported, N contradicted, N inconclusive" too; another test redraws the file from
the committed database and compares.
"""

from __future__ import annotations

import importlib.util
import re
import shlex
import subprocess
import sys
from functools import cache
from pathlib import Path

import pytest

from conftest import REPO, run_fa

PAGES = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
MARKER = re.compile(r"^<!-- (output of|figures from): (fa plan [^>]*--dry-run[^>]*?) -->\n", re.M)
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
ROW = re.compile(r"^\W*([a-z][\w-]*)\W+(\d+)\W+(\d+)\W+(\d+\.\d+)\W*$")


def _markers() -> list[tuple[Path, str, str, str]]:
    """(page, kind, command, the text the marker governs) for every marker in the pages."""
    found = []
    for page in PAGES:
        text = page.read_text()
        for match in MARKER.finditer(text):
            rest = text[match.end():]
            body = re.split(r"\n\s*\n", rest.lstrip("\n"), maxsplit=1)[0]
            found.append((page, match.group(1), match.group(2), body))
    return found


@cache
def _plan_rows(command: str, db: str) -> dict[str, tuple[int, int, float]]:
    """Run ``fa plan ... --dry-run`` against ``db`` and read its table: phase -> (add, planned, hours)."""
    args = [str(REPO / a) if a.startswith("jobs/") else a for a in shlex.split(command)[1:]]  # as run in the checkout
    result = run_fa(*args, "--db", db)
    assert result.returncode == 0, result.stderr
    rows = {}
    for line in result.stdout.splitlines():
        match = ROW.match(line)
        if match:
            rows[match.group(1)] = (int(match.group(2)), int(match.group(3)), float(match.group(4)))
    assert "total" in rows, result.stdout
    return rows


def test_site_builds_strictly(tmp_path: Path) -> None:
    if importlib.util.find_spec("mkdocs") is None:
        pytest.skip("mkdocs is not installed (it is in the test extra: pip install -e '.[test]')")
    result = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--config-file", str(REPO / "mkdocs.yml"),
         "--site-dir", str(tmp_path / "site")],
        capture_output=True, text=True, timeout=300,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert (tmp_path / "site" / "index.html").exists()


def test_readme_links_resolve() -> None:
    text = (REPO / "README.md").read_text()
    links = [link for link in LINK.findall(text) if not re.match(r"[a-z]+:", link) and not link.startswith("#")]
    assert links
    missing = [link for link in links if not (REPO / link.split("#")[0]).exists()]
    assert not missing, f"README links to files that are not in the repository: {missing}"


def test_readme_anchors_into_docs_exist() -> None:
    """A README link to docs/PAGE.md#anchor names a heading of that page (as mkdocs slugs it)."""
    from markdown.extensions.toc import slugify

    text = (REPO / "README.md").read_text()
    for link in LINK.findall(text):
        if link.startswith("docs/") and "#" in link:
            page, anchor = link.split("#")
            headings = re.findall(r"^#+ (.+)$", (REPO / page).read_text(), flags=re.M)
            assert anchor in {slugify(h, "-") for h in headings}, f"README: no heading for {link}"


def test_paths_named_in_the_docs_exist() -> None:
    """Every repository path a page names in backticks (fa_cli/..., tests/..., bench/...) is there."""
    pattern = re.compile(r"`((?:fa_cli|tests|bench|jobs|claims|results|docs)/[\w./-]*)`")
    missing = []
    for page in PAGES:
        for path in pattern.findall(page.read_text()):
            if not (REPO / path.rstrip("/")).exists():
                missing.append(f"{page.relative_to(REPO)}: {path}")
    assert not missing, "paths named in the docs that are not in the repository:\n" + "\n".join(missing)


def test_quick_start_commands_agree() -> None:
    """docs/index.md shows the README's two set-up commands character for character, and
    ``.ci/run`` runs the second, the test command, exactly as the README gives it."""
    readme = (REPO / "README.md").read_text()
    commands = [line.strip() for line in readme.splitlines() if line.startswith("    python3 -m venv .venv")]
    assert len(commands) == 2
    index = (REPO / "docs" / "index.md").read_text()
    for command in commands:
        assert f"    {command}\n" in index
    assert (REPO / ".ci" / "run").read_text().splitlines()[-1] == commands[1]


def test_every_quoted_cpu_hour_figure_is_checked() -> None:
    """A CPU-hour figure in README.md or docs/ stands under a marker naming its command."""
    governed: dict[Path, list[str]] = {}
    for page, _, _, body in _markers():
        governed.setdefault(page, []).append(body)
    unchecked = []
    for page in PAGES:
        for paragraph in re.split(r"\n\s*\n", page.read_text()):
            if re.search(r"\d\.\d CPU-hours", paragraph) and paragraph.strip() not in governed.get(page, []):
                unchecked.append(f"{page.relative_to(REPO)}: {paragraph.strip()[:80]}")
    assert not unchecked, "CPU-hours quoted without a marker naming the command:\n" + "\n".join(unchecked)


def test_shipped_specs_sizes_match_the_command(tmp_path: Path) -> None:
    """The table of shipped specs in docs/specs.md gives each spec's job count as its dry run prints it."""
    text = (REPO / "docs" / "specs.md").read_text()
    sizes = re.findall(r"^\| `(jobs/\w+\.toml)` \|.*\| (\d+) jobs \|$", text, flags=re.M)
    assert {spec for spec, _ in sizes} == {str(p.relative_to(REPO)) for p in (REPO / "jobs").glob("*.toml")}
    for spec, jobs in sizes:
        total_jobs, _, _ = _plan_rows(f"fa plan {spec} --dry-run", str(tmp_path / "no-such.sqlite"))["total"]
        assert int(jobs) == total_jobs, f"docs/specs.md: {spec} is {jobs} jobs; its dry run plans {total_jobs}"


def test_plan_figures_in_the_docs_match_the_command(tmp_path: Path) -> None:
    markers = _markers()
    # The figures the README and the curriculum and cluster pages quote must all be checked.
    assert {page.name for page, *_ in markers} >= {"README.md", "specs.md", "clusters.md"}
    db = str(tmp_path / "no-such.sqlite")
    for page, kind, command, body in markers:
        rows = _plan_rows(command, db)
        where = f"{page.relative_to(REPO)} ({command})"
        if kind == "output of":
            quoted = {}
            for line in body.splitlines():
                match = ROW.match(line)
                if match:
                    quoted[match.group(1)] = (int(match.group(2)), int(match.group(3)), float(match.group(4)))
            assert quoted == rows, f"{where}: the quoted table is out of date; the command prints {rows}"
        else:
            plain = body.replace("*", "").replace(",", "")
            jobs = [int(n) for n in re.findall(r"(\d+) jobs\b", plain)]
            hours = [float(x) for x in re.findall(r"(\d+\.\d) CPU-hours", plain)]
            assert jobs or hours, f"{where}: the marker's paragraph quotes no figure"
            total_jobs, _, total_hours = rows["total"]
            assert all(n == total_jobs for n in jobs), f"{where}: quotes {jobs} jobs; the command: {total_jobs}"
            assert all(x == total_hours for x in hours), f"{where}: quotes {hours} CPU-hours; the command: {total_hours}"


FILE_MARKER = re.compile(r"^<!-- (figures|every figure on this page) from: ((?:results/[\w/.-]+ ?)+) -->\n", re.M)
TALLY = re.compile(r"\d+ supported, \d+ contradicted, \d+ inconclusive")
DECIMAL = re.compile(r"(?:(?<=[\s(\[])-)?\d[\d,]*\.\d+")  # a minus only where it is a sign, not a range's dash


def _file_markers() -> list[tuple[Path, list[str], str]]:
    """(page, the files or folders named, the text governed: its paragraph, or the page outside code blocks)."""
    found = []
    for page in PAGES:
        text = page.read_text()
        for match in FILE_MARKER.finditer(text):
            if match.group(1) == "figures":
                body = re.split(r"\n\s*\n", text[match.end():].lstrip("\n"), maxsplit=1)[0]
            else:
                body = re.sub(r"^    .*$", "", MARKER.sub("", text), flags=re.M)  # indented blocks are commands
            found.append((page, match.group(2).split(), body))
    return found


def _source_text(paths: list[str]) -> str:
    files = [f for p in paths for f in ((REPO / p).rglob("*") if (REPO / p).is_dir() else [REPO / p])]
    return "\n".join(f.read_text() for f in sorted(files) if f.suffix in (".md", ".txt"))


def test_figures_quoted_from_the_committed_report_stand_in_it() -> None:
    markers = _file_markers()
    assert {page.name for page, _, _ in markers} >= {"README.md", "results.md"}
    for page, paths, body in markers:
        source = _source_text(paths)
        tokens = {n.lstrip("-") for n in DECIMAL.findall(source)}  # unsigned: the docs may quote b - a as -(a - b)
        numbers = [n.lstrip("-") for n in DECIMAL.findall(body)]
        assert numbers or TALLY.search(body), f"{page.name}: the text under the marker for {paths} quotes no figure"
        missing = [n for n in numbers if n not in tokens]
        assert not missing, f"{page.name}: {missing} are not in {' '.join(paths)} (redraw it, or quote what it says)"
        for tally in TALLY.findall(body):
            assert tally in source, f"{page.name}: '{tally}' is not in {' '.join(paths)}"


@pytest.mark.slow
def test_the_committed_claims_table_is_what_fa_report_writes(tmp_path: Path) -> None:
    """results/report/claims.md, which the README quotes, is the report of the committed database."""
    db = tmp_path / "lunarlander.sqlite"
    db.write_bytes((REPO / "results" / "lunarlander.sqlite").read_bytes())
    result = run_fa("report", "--db", str(db), "--claims", str(REPO / "claims" / "lunarlander.toml"), "--out", str(tmp_path / "r"))
    assert result.returncode == 0, result.stderr

    def rows(text: str) -> list[str]:  # the claims' rows and the tally, not the line naming the paths
        return [line.split("**Headline**")[-1] for line in text.splitlines() if line.startswith("| **") or TALLY.search(line)]

    assert rows((tmp_path / "r" / "claims.md").read_text()) == rows((REPO / "results" / "report" / "claims.md").read_text())
