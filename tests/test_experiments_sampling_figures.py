"""experiments.sampling_figures: the sampling ablation's figures and sparsity table on minimal settings."""

import csv

import pytest

from darswin_jax import sampling
from darswin_jax.experiments import sampling_figures


@pytest.mark.slow
def test_sampling_figures_and_sparsity_csv(tmp_path, capsys):
    assert sampling_figures.main(["--out", str(tmp_path)]) == 0
    for name in ("samples.png", "curves.png", "sparsity.png"):
        assert (tmp_path / name).stat().st_size > 10_000, name
    rows = list(csv.DictReader((tmp_path / "sparsity.csv").open()))
    assert len(rows) == 3 * 21 and {r["spacing"] for r in rows} == set(sampling.SPACINGS)
    gap = {(r["spacing"], float(r["xi"])): float(r["max_radial_gap_px"]) for r in rows}
    assert gap[("g", 0.0)] == pytest.approx(float(sampling.sparsity(0.0)), rel=1e-5)
    # The paper's story (fig. 3): uniform θ leaves holes at ξ = 0, uniform tan θ at ξ = 1, g neither.
    assert gap[("theta", 0.0)] > 3 * gap[("g", 0.0)] and gap[("tan", 1.0)] > 3 * gap[("g", 1.0)]
    worst = {s: max(v for (sp, _), v in gap.items() if sp == s) for s in sampling.SPACINGS}
    assert worst["g"] < min(worst["theta"], worst["tan"])
    assert "largest ring gap" in capsys.readouterr().out
