"""Refitting a trained checkpoint's sigma calibration on other prepared recordings (povl calibrate)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from povl.models import load_checkpoint
from povl.train.recalibrate import ellipse_shares, recalibrate, uncalibrated_outputs
from povl.train.validation import IDEAL_COVERAGE
from tests.conftest import run_povl


def _deviation(shares: dict[str, list[float]]) -> float:
    return float(sum(np.sum((np.asarray(shares[k]) - ideal) ** 2)
                     for k, ideal in zip(("within_1sigma", "within_2sigma"), IDEAL_COVERAGE, strict=True)))


def test_recalibration_fits_the_given_val_split_and_keeps_the_weights(small_checkpoint: Path, short_prepared: Path,
                                                                      tmp_path: Path) -> None:
    report = recalibrate(small_checkpoint, [short_prepared], tmp_path / "ck", samples=3000, seed=1)
    entry = report["folders"][str(short_prepared)]
    assert entry["samples"] > 500
    assert _deviation(entry["after"]) < _deviation(entry["before"])
    original, _ = load_checkpoint(small_checkpoint)
    refitted, meta = load_checkpoint(tmp_path / "ck")
    np.testing.assert_allclose(refitted.sigma_calibration.numpy(), report["factor"], rtol=1e-6)
    np.testing.assert_allclose(refitted.sigma_floor.numpy(), report["floor"], rtol=1e-6)
    assert meta["recalibration"]["fitted_on"][0]["recordings"] == [2]  # the val recording of short_prepared
    for name, weight in original.state_dict().items():
        if name not in ("sigma_calibration", "sigma_floor"):
            torch.testing.assert_close(refitted.state_dict()[name], weight)
    # the shares the report states are those of the written checkpoint's own calibration
    outputs, _ = uncalibrated_outputs(refitted, short_prepared, "val", 3000, 1)
    one, two = ellipse_shares(outputs, refitted.sigma_calibration.double().numpy(),
                              refitted.sigma_floor.double().numpy(), refitted.target_scale.double().numpy())
    np.testing.assert_allclose(one, entry["after"]["within_1sigma"])
    np.testing.assert_allclose(two, entry["after"]["within_2sigma"])


def test_povl_calibrate_rejects_bad_input(small_checkpoint: Path, short_prepared: Path, tmp_path: Path) -> None:
    not_prepared = run_povl("calibrate", "--model", str(small_checkpoint), "--data", str(tmp_path),
                            "--out", str(tmp_path / "ck"))
    assert not_prepared.returncode == 2 and "not a prepared folder" in not_prepared.stderr
    over_itself = run_povl("calibrate", "--model", str(small_checkpoint), "--data", str(short_prepared),
                           "--out", str(small_checkpoint))
    assert over_itself.returncode == 2 and "new folder" in over_itself.stderr
    no_checkpoint = run_povl("calibrate", "--model", str(tmp_path), "--data", str(short_prepared),
                             "--out", str(tmp_path / "ck"))
    assert no_checkpoint.returncode == 2 and "not a checkpoint" in no_checkpoint.stderr
    for result in (not_prepared, over_itself, no_checkpoint):
        assert "Traceback" not in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "ck").exists()
