"""The AP-against-layers figure: its line styles and the PNG it writes."""

from __future__ import annotations

from pathlib import Path

from ragno.pictures.plots import ap_by_layers, line_styles


def test_presets_pairs_share_a_colour_all_dashed_few_solid() -> None:
    styles = line_styles(["PP_all", "PP_few", "3D_all", "3D_few", "Cam_few"])
    assert styles[0][0] == styles[1][0] and styles[0][2] == styles[1][2]  # one family: one colour and marker
    assert (styles[0][1], styles[1][1]) == ("--", "-")
    assert len({s[0] for s in styles}) == 3  # PP, 3D and the unpaired Cam_few
    assert styles[4][1] == "-"
    # Two models of one preset (an ablation) are not a pair: each its own colour, both solid.
    ablation = line_styles(["Cam_few merge=softmax", "Cam_few merge=max", "Cam_all"])
    assert len({s[0] for s in ablation}) == 3 and {s[1] for s in ablation} == {"-"}


def test_ap_by_layers_writes_a_png_with_bands(tmp_path: Path) -> None:
    curves = {"3D_all": {"Car": {64: 0.8, 8: 0.4}, "mAP": {64: 0.6, 8: 0.3}},
              "3D_few": {"Car": {64: 0.7, 8: 0.6}, "mAP": {64: 0.5, 8: 0.4}}}
    bands = {m: {p: {64: 0.02, 8: 0.05} for p in c} for m, c in curves.items()}
    out = ap_by_layers(curves, ["Car", "mAP"], tmp_path / "f" / "ap.png", bands=bands)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
    assert [p.name for p in out.parent.iterdir()] == ["ap.png"]  # written atomically: no temporary left
