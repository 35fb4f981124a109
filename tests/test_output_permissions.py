"""Outputs get the modes the umask asks for, like any other tool's (0644 and 0755 under umask 022)."""

from __future__ import annotations

import os
import shutil
import stat
from collections.abc import Iterator
from pathlib import Path

import pytest

from povl.atomic import atomic_directory, atomic_path, current_umask, write_json_atomic, write_text_atomic
from povl.features import prepare
from povl.models import MODEL_PRESETS, POVL, save_checkpoint

MODES = {0o022: (0o644, 0o755), 0o077: (0o600, 0o700), 0o002: (0o664, 0o775)}


@pytest.fixture(params=sorted(MODES), ids=lambda mask: f"umask{mask:03o}")
def umask(request: pytest.FixtureRequest) -> Iterator[int]:
    """Run the test under the parametrised umask; the previous one is restored afterwards."""
    previous = os.umask(request.param)
    try:
        yield request.param
    finally:
        os.umask(previous)


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def assert_tree_modes(root: Path, umask: int) -> None:
    file_mode, dir_mode = MODES[umask]
    assert mode(root) == dir_mode, f"{root}: {mode(root):o}"
    for path in root.rglob("*"):
        expected = dir_mode if path.is_dir() else file_mode
        assert mode(path) == expected, f"{path}: {mode(path):o}, expected {expected:o}"


def test_current_umask_reads_without_changing(umask: int) -> None:
    assert current_umask() == umask
    assert current_umask() == umask


def test_atomic_files(tmp_path: Path, umask: int) -> None:
    file_mode, _ = MODES[umask]
    write_text_atomic(tmp_path / "report.html", "<html></html>")
    write_json_atomic(tmp_path / "nested" / "summary.json", {"a": 1})
    with atomic_path(tmp_path / "figure.png") as tmp:
        tmp.write_bytes(b"png")
    for name in ("report.html", "nested/summary.json", "figure.png"):
        assert mode(tmp_path / name) == file_mode, name
    assert sorted(p.name for p in tmp_path.iterdir()) == ["figure.png", "nested", "report.html"]


def test_atomic_directory(tmp_path: Path, umask: int) -> None:
    target = tmp_path / "prepared" / "rec_01"
    with atomic_directory(target) as tmp:
        (tmp / "features.npy").write_bytes(b"x")
        (tmp / "sub").mkdir()
    assert_tree_modes(tmp_path / "prepared", umask)
    with atomic_directory(target) as tmp:
        (tmp / "again.npy").write_bytes(b"y")
    assert [p.name for p in target.iterdir()] == ["again.npy"]
    assert_tree_modes(tmp_path / "prepared", umask)


def test_checkpoint_folder(tmp_path: Path, umask: int) -> None:
    save_checkpoint(tmp_path / "checkpoints" / "tiny", POVL(MODEL_PRESETS["tiny"]), {"note": "test"})
    assert {p.name for p in (tmp_path / "checkpoints" / "tiny").iterdir()} == {"model.safetensors", "config.json"}
    assert_tree_modes(tmp_path / "checkpoints", umask)


def test_prepared_folder(short_dataset: Path, tmp_path: Path, umask: int) -> None:
    dataset = tmp_path / "dataset"
    (dataset / "data").mkdir(parents=True)
    for name in ("tracks", "tracksMeta", "recordingMeta"):
        shutil.copy(short_dataset / "data" / f"03_{name}.csv", dataset / "data")
    shutil.copytree(short_dataset / "maps", dataset / "maps")
    splits = tmp_path / "splits.yaml"
    splits.write_text("train: [3]\n")
    manifest, _ = prepare(dataset, tmp_path / "cache" / "prepared", splits_file=splits, workers=1, progress=False)
    assert (tmp_path / "cache" / "prepared" / manifest["recordings"][0]["dir"] / "features.npy").is_file()
    assert_tree_modes(tmp_path / "cache", umask)
