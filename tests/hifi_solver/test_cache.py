import numpy as np

from hifi_solver.disk_cache import cache_key, load_arrays, store_arrays


def test_round_trip_and_key_sensitivity(tmp_path, monkeypatch):
    monkeypatch.setenv("TLOCR_CACHE_DIR", str(tmp_path))
    heights = np.arange(12.0).reshape(3, 4)
    key = cache_key("demo", [heights], e_star=1.0)
    assert load_arrays("demo", key) is None
    store_arrays("demo", key, {"a": heights, "b": np.ones(2)})
    loaded = load_arrays("demo", key)
    np.testing.assert_array_equal(loaded["a"], heights)
    assert cache_key("demo", [heights], e_star=1.0) == key
    assert cache_key("demo", [heights], e_star=2.0) != key
    assert cache_key("demo", [heights.T.copy()], e_star=1.0) != key  # same bytes, other shape
    changed = heights.copy()
    changed[0, 0] = 1e-300
    assert cache_key("demo", [changed], e_star=1.0) != key
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
