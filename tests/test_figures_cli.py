import pandas as pd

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
