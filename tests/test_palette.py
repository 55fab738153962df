"""One palette, one meaning per colour: an arch has the same colour in every figure (clean curves,
the noise grid, the diagnostics), read back from the figure objects; the colours that mean
something else (noise, real features, entropy) are none of the archs'."""

from __future__ import annotations

import numpy as np
from matplotlib.colors import to_hex, to_rgb

from fa_cli import plots
from fa_cli.report import diagnostics
from fa_cli.architectures import ARCH_COLOURS, ARCHS
from fa_cli.plots import CurveSeries

LUNAR = "LunarLanderContinuous-v3"


def _series(arch: str, dims: int = 0) -> CurveSeries:
    steps = np.array([0.0, 1000.0, 2000.0])
    mean = np.array([-100.0, 0.0, 50.0]) + len(arch)
    return CurveSeries(label=arch, arch=arch, timesteps=steps, mean=mean, low=mean - 5, high=mean + 5, dims=dims)


def _line_colours(fig) -> dict[str, str]:
    """Each labelled curve's colour, as the figure holds it (legend handles and helper lines have no arch label)."""
    return {line.get_label(): to_hex(line.get_color()) for ax in fig.axes for line in ax.get_lines()
            if line.get_label() in ARCHS}


def test_an_arch_has_one_colour_in_clean_and_noise_figures() -> None:
    clean = plots.clean_figure(LUNAR, [_series(a) for a in ARCHS], ylabel="return")
    grid = plots.noise_grid_figure({("uniform", LUNAR): [_series(a, 20) for a in ARCHS]}, ["uniform"], [LUNAR],
                                   stacks={LUNAR: 4}, ylabel="return")
    expected = {a: to_hex(ARCH_COLOURS[a]) for a in ARCHS}
    assert _line_colours(clean) == expected
    assert _line_colours(grid) == expected
    assert len(set(expected.values())) == len(ARCHS)  # one colour, one arch


def test_the_other_colours_mean_one_thing_each_and_no_arch() -> None:
    arch_rgbs = {to_hex(c) for c in ARCH_COLOURS.values()}
    others = [plots.NOISE_COLOUR, plots.REAL_COLOUR, plots.ENTROPY_COLOUR, *plots._FALLBACK_COLOURS]
    assert not arch_rgbs & {to_hex(c) for c in others}
    assert len({to_hex(c) for c in others}) == len(others)


def test_diagnostics_shades_keep_the_arch_hue() -> None:
    for arch, colour in ARCH_COLOURS.items():
        base = np.array(to_rgb(colour))
        for amount in (-0.45, 0.0, 0.45):
            shade = np.array(to_rgb(diagnostics._shade(colour, amount)))
            # The same hue: the shade lies on the line from the colour to white or black.
            target = np.ones(3) if amount > 0 else np.zeros(3)
            assert np.allclose(shade, base + abs(amount) * (target - base), atol=1 / 255), (arch, amount)
