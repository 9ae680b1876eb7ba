import numpy as np
import pytest

from lumenpose.sensors.errors import LayoutError
from lumenpose.sensors.layouts import (
    Layout,
    ccd_paper_anchors,
    ccd_paper_layout,
    load_layout,
    psd_paper_emitters,
    psd_paper_frequencies_hz,
    psd_paper_layout,
    save_layout,
)


def test_ccd_table2_anchors():
    A = ccd_paper_anchors()
    assert A.shape == (36, 3)
    assert A[0] == pytest.approx([0.41666, 0.41666, 3.0])  # A1
    assert A[18] == pytest.approx([0.41666, 2.91666, 3.0])  # A19
    assert A[35] == pytest.approx([4.58333, 4.58333, 3.0])  # A36
    assert A[1, 0] == pytest.approx(1.25) and A[6, 1] == pytest.approx(1.25)


def test_psd_table1_emitters():
    E = psd_paper_emitters()
    assert E.shape == (4, 3)
    assert E[1] == pytest.approx([3.758, 4.893, 2.274])
    assert psd_paper_frequencies_hz().tolist() == [6000, 8000, 10000, 14000]


@pytest.mark.parametrize("suffix", [".csv", ".json", ".toml"])
def test_layout_file_round_trip(tmp_path, suffix):
    for lay in (psd_paper_layout(), ccd_paper_layout()):
        path = tmp_path / f"l{suffix}"
        save_layout(lay, path)
        back = load_layout(path)
        assert back.ids.tolist() == lay.ids.tolist()
        assert np.array_equal(back.positions_m, lay.positions_m)
        assert np.array_equal(np.isnan(back.freqs_hz), np.isnan(lay.freqs_hz))
        assert np.allclose(np.nan_to_num(back.freqs_hz), np.nan_to_num(lay.freqs_hz))


BAD_CSV = {
    "id,x,y\n1,0,0\n": "header lacks column.*z",
    "id,x,y,z\n1,0,0,3\n2,1,nan,3\n": "line 3: y = 'nan' is not finite",
    "id,x,y,z\n1,0,0,3\n1,1,1,3\n": "line 3: duplicate anchor id 1",
    "id,x,y,z\n1,0,zero,3\n": "line 2: y = 'zero' is not a number",
    "id,x,y,z\n1,0,0\n": "line 2: 3 fields",
    "id,x,y,z\n1.5,0,0,3\n": "line 2: id '1.5' is not an integer",
    "id,x,y,z,freq_hz\n1,0,0,3,-5\n": "line 2: freq_hz",
    "": "empty file",
}


@pytest.mark.parametrize(("text", "msg"), list(BAD_CSV.items()))
def test_bad_csv_is_refused_naming_the_line(tmp_path, text, msg):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(LayoutError, match=msg):
        load_layout(path)


def test_bad_json_and_toml(tmp_path):
    (tmp_path / "a.json").write_text('{"anchors": [{"id": 1, "x": 0, "y": 0}]}')
    with pytest.raises(LayoutError, match="anchor entry 1: missing z"):
        load_layout(tmp_path / "a.json")
    (tmp_path / "b.json").write_text('{"anchors": [\n{"id": 1,, }]}')
    with pytest.raises(LayoutError, match="line 2: invalid JSON"):
        load_layout(tmp_path / "b.json")
    (tmp_path / "c.toml").write_text("[[anchors]]\nid = 1\nx = 0\ny = 0\nz = nan\n")
    with pytest.raises(LayoutError, match="anchor entry 1: z = nan is not finite"):
        load_layout(tmp_path / "c.toml")
    (tmp_path / "d.txt").write_text("")
    with pytest.raises(LayoutError, match="unknown layout format"):
        load_layout(tmp_path / "d.txt")


def test_layout_lookup_unknown_id():
    lay = psd_paper_layout()
    assert lay.position(2) == pytest.approx([3.758, 4.893, 2.274])
    with pytest.raises(KeyError, match="unknown anchor id 9"):
        lay.position(9)
    with pytest.raises(LayoutError, match="duplicate"):
        Layout(np.array([1, 1]), np.zeros((2, 3)), np.full(2, np.nan))
