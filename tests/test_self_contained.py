"""The repository stands alone: nothing reads a folder beside the checkout, and the demo's real logs are inside it.

A clone on a new machine has no material folder beside it; code or tests that reach for one crash there (or skip) while passing
on a developer's machine. The real public logs live in ``data/samples`` with their licences.
"""

from __future__ import annotations

import re
from pathlib import Path

from app.services.demo import demo_files, sample_data_dir
from tests.samples import ROOT, SAMPLES

# Built from pieces so that this file does not match itself.
_SHARED = "sha" + "red"
OUTSIDE = re.compile(
    rf"\.\./{_SHARED}\b|/work/{_SHARED}\b"  # a literal path
    rf"|[\"']{_SHARED}[\"']\s*/"  # the folder's name / "data" (pathlib)
    rf"|/\s*[\"']{_SHARED}[\"']"  # parents[n] / the folder's name
    rf"|parents\[\d\]\.parent\b"  # the checkout's parent folder
)
SCANNED = ("app", "tests", "bench", "migrations")
SCANNED_FILES = ("Makefile", "pyproject.toml", "Dockerfile", "docker-compose.yml", "alembic.ini")


def _files():
    for top in SCANNED:
        for path in sorted((ROOT / top).rglob("*")):
            if path.is_file() and path.suffix in {".py", ".R", ".sh", ".toml", ".ini", ".cfg", ".json", ""}:
                yield path
    for name in SCANNED_FILES:
        yield ROOT / name


def test_nothing_reads_a_folder_beside_the_checkout():
    offenders = []
    for path in _files():
        if path == Path(__file__).resolve() or "__pycache__" in path.parts:
            continue
        for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            if OUTSIDE.search(line):
                offenders.append(f"{path.relative_to(ROOT)}:{lineno}: {line.strip()}")
    assert not offenders, "reads outside the repository:\n" + "\n".join(offenders)


def test_the_pattern_catches_the_ways_code_reached_outside():
    for line in (  # {s}: the folder's name, filled in below (so no line here names it)
        'ROOT.parent / "{s}" / "data"',
        'Path(__file__).resolve().parents[3] / "{s}" / "data"',
        "S=../{s}/data/obd-can-capture",
        "Path(__file__).resolve().parents[2].parent",
    ):
        assert OUTSIDE.search(line.format(s=_SHARED)), line
    assert not OUTSIDE.search('ROOT / "data" / "samples"')


def test_every_sample_folder_has_its_licence_and_provenance():
    folders = sorted(p for p in SAMPLES.iterdir() if p.is_dir())
    assert [p.name for p in folders] == ["carscanner-volvo-v40", "obd-can-capture", "openacc-zalazone"]
    for folder in folders:
        readme = (folder / "README.md").read_text()
        assert "Source:" in readme and "icense" in readme, folder.name
    for folder in ("carscanner-volvo-v40", "obd-can-capture"):
        assert "MIT License" in (SAMPLES / folder / "LICENSE").read_text()
    assert "CC BY 4.0" in (SAMPLES / "README.md").read_text()  # attribution of the OpenACC file


def test_demo_uploads_the_real_sample_logs(tmp_path, monkeypatch):
    monkeypatch.delenv("ECOLEAF_DEMO_DATA", raising=False)
    assert sample_data_dir().resolve() == SAMPLES.resolve()
    files = demo_files(tmp_path, synthetic=False)
    assert sorted(f.filename for f in files) == [
        "2019-03-06 07-14-35.csv",
        "2019-03-22 07-20-09.csv",
        "3BA199E2_00000164_00000002-60FE415D.log",
        "3BA199E2_00000164_00000003-60FE43B2.log",
    ]
    can = next(f for f in files if f.filename.endswith("0002-60FE415D.log"))
    assert (
        can.data == (SAMPLES / "obd-can-capture" / can.filename).read_bytes() and len(can.data) == 3_522_556
    )
