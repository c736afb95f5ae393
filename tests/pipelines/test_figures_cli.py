import pandas as pd
import pytest

from pipelines.cli import main


def test_figures_cavitation_writes_pngs_and_their_data(tmp_path, capsys):
    assert main(["figures", "cavitation", "--out", str(tmp_path)]) == 0
    written = capsys.readouterr().out.split()
    assert sorted(p.rsplit("/", 1)[-1] for p in written) == ["fig4_double_parabolic_slider.png", "fig6_beta_study.png"]
    for name in ("fig4_double_parabolic_slider", "fig6_beta_study"):
        assert (tmp_path / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    fig4 = pd.read_csv(tmp_path / "fig4_double_parabolic_slider.csv")
    assert fig4.pressure_haggstrom.min() < 0 <= fig4.pressure_lcp.min() + 1e-3  # Häggström dips below ambient
    fig6 = pd.read_csv(tmp_path / "fig6_beta_study.csv")
    assert len(fig6) == 2 * 4 * 7
    # The paper's finding: a wide transition costs more load near reversal than at mid-stroke.
    at_widest = fig6[fig6.beta == fig6.beta.max()].groupby("condition").relative_error.apply(lambda e: e.abs().max())
    assert at_widest["close to reversal"] > 5 * at_widest["mid-stroke"]


@pytest.mark.slow
def test_figures_paper_writes_its_plots_and_the_reversal_measures(tmp_path, capsys):
    """`tlocr figures paper` (13 cycle runs): the PNGs, the step curves of every run and the bump
    measured for the u_lim set at both dead centres, decreasing with u_lim as in Fig. 7."""
    assert main(["figures", "paper", "--out", str(tmp_path)]) == 0
    written = sorted(p.rsplit("/", 1)[-1] for p in capsys.readouterr().out.split())
    assert written == ["fig10_fmep.png", "fig11_friction.png", "fig7_moft.png", "fig9_moft.png"]
    measures = pd.read_csv(tmp_path / "fig7_reversals.csv")
    assert len(measures) == 12  # six u_lim values, two dead centres
    for _, centre in measures.groupby("dead_centre"):
        humps = centre.sort_values("u_lim").hump_nm.to_numpy()
        assert (humps[:-1] > humps[1:]).all()
    angles = pd.read_csv(tmp_path / "fig7_u_lim_0.0.csv").crank_angle_deg.diff().dropna()
    assert angles.max() - angles.min() > 0.1  # the solver's uneven steps, not the 1 deg grid
