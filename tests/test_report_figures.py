"""The figures as a reader sees them: axis ranges from the means, widths told apart by more than dashes."""

from __future__ import annotations

from pathlib import Path

import matplotlib.image
import numpy as np

from fa_cli.plots import WIDTH_MARKERS, WIDTH_STYLES, CurveSeries, _mean_limits, plot_noise_grid

LUNAR = "LunarLanderContinuous-v3"


def _series(arch: str, dims: int, mean: np.ndarray, half: np.ndarray) -> CurveSeries:
    t = np.arange(1, len(mean) + 1) * 1000.0
    return CurveSeries(f"{arch} {dims}", arch, t, mean, mean - half, mean + half, dims=dims)


def test_one_wide_band_does_not_set_the_axis(tmp_path: Path) -> None:
    steady = _series("mlp", 10, np.linspace(-100, 250, 20), np.full(20, 20.0))
    dip = np.linspace(-100, 200, 20)
    dip[8] = -400
    wild = _series("hard_gated_attention", 20, dip, np.where(np.arange(20) == 8, 1400.0, 30.0))
    low, high = _mean_limits([[steady, wild]])
    assert -500 < low < -400 and 250 < high < 320  # the -1800 end of the wide band is clipped, not shown
    paths = plot_noise_grid({("uniform", LUNAR): [steady, wild]}, ["uniform"], [LUNAR], stacks={LUNAR: 4},
                            ylabel="eval return", out_dir=tmp_path)
    image = matplotlib.image.imread(paths[0])
    assert image.shape[0] > 300 and image.shape[1] > 300


def test_widths_differ_by_marker_and_dash() -> None:
    assert len({str(WIDTH_STYLES[w]) for w in (10, 20, 40, 100)}) == 4
    assert len({WIDTH_MARKERS[w] for w in (10, 20, 40, 100)}) == 4
