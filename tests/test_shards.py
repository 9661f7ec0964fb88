"""Shard round trip, determinism and refusal of bad shards; the PyTorch Dataset."""

import numpy as np
import pandas as pd
import pytest

from .conftest import class_fields

from nbv.learn.dataset import NBVDataset
from nbv.io import NBVError, sha256_file
from nbv.shards import (PER_CLASS, PER_EXAMPLE, dequantise, quantise, read_index, read_shard, write_index,
                        write_shard)


def fake(n=5, r=32, seed=0, labels=None):
    rng = np.random.default_rng(seed)
    grids = quantise(rng.random((n, r, r, r)))
    fields = {k: rng.integers(0, 14, n) if k == "labels" else rng.random(n) for k in PER_EXAMPLE}
    if labels is not None:
        fields["labels"] = labels
    fields.update(class_fields(fields["labels"], seed))
    return grids, fields, np.full((n, 10), -1)


def test_quantisation_error_and_unknown_is_exact():
    p = np.linspace(0, 1, 10001)
    assert np.abs(dequantise(quantise(p)) - p).max() <= 1 / 508 + 1e-9
    assert dequantise(quantise(np.array([0.5])))[0] == 0.5


def test_round_trip_and_same_bytes(tmp_path):
    g, f, v = fake()
    side = write_shard(tmp_path / "a.npz", g, f, v, {"object": "a"})
    write_shard(tmp_path / "b.npz", g, f, v, {"object": "a"})
    assert sha256_file(tmp_path / "a.npz") == sha256_file(tmp_path / "b.npz") == side["sha256"]
    s = read_shard(tmp_path / "a.npz", resolution=32)
    np.testing.assert_array_equal(s.grids, g)
    np.testing.assert_array_equal(s.labels, f["labels"])
    np.testing.assert_allclose(s.fields["gain"], f["gain"].astype(np.float32))
    # readable with NumPy alone, no pickle
    with np.load(tmp_path / "a.npz", allow_pickle=False) as z:
        assert z["grids"].dtype == np.uint8
        df = pd.DataFrame({k: z[k] for k in PER_EXAMPLE})
    assert len(df) == 5
    assert not list(tmp_path.glob(".*tmp*"))
    # schema /2: what the oracle knew of every candidate, (N, 14) each, round-tripped
    for k, dt in PER_CLASS.items():
        assert s.fields[k].shape == (5, 14) and s.fields[k].dtype == dt
        np.testing.assert_array_equal(s.fields[k], np.asarray(f[k], dt))
    assert side["schema"] == "nbv-shard/2"


def test_schema_1_is_refused_with_how_to_rebuild(tmp_path):
    import json

    g, f, v = fake()
    write_shard(tmp_path / "a.npz", g, f, v, {"object": "a"})
    side = json.loads((tmp_path / "a.json").read_text())
    side["schema"] = "nbv-shard/1"
    (tmp_path / "a.json").write_text(json.dumps(side))
    with pytest.raises(NBVError, match=r"a\.npz.*nbv-shard/1.*rebuild.*rerun"):
        read_shard(tmp_path / "a.npz")
    with pytest.raises(NBVError, match="class_gain"):
        f2 = dict(f)
        f2["class_gain"] = f["class_gain"][:, :7]
        write_shard(tmp_path / "b.npz", g, f2, v, {"object": "b"})


def test_refuses_truncated_corrupt_and_inconsistent(tmp_path):
    g, f, v = fake()
    p = tmp_path / "a.npz"
    write_shard(p, g, f, v, {"object": "a"})
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(NBVError, match="checksum mismatch"):
        read_shard(p)
    with pytest.raises(NBVError, match="truncated or corrupt"):
        read_shard(p, verify=False)
    write_shard(p, g, f, v, {"object": "a"})
    b = bytearray(p.read_bytes())
    b[-100] ^= 0xFF
    p.write_bytes(bytes(b))
    with pytest.raises(NBVError, match="checksum"):
        read_shard(p)
    write_shard(p, *fake(r=16), {"object": "a"})
    with pytest.raises(NBVError, match=r"expected \(32, 32, 32\)"):
        read_shard(p, resolution=32)
    (tmp_path / "a.json").unlink()
    with pytest.raises(NBVError, match="file not found"):
        read_shard(p)


def test_labels_out_of_range(tmp_path):
    with pytest.raises(NBVError, match="labels outside"):
        write_shard(tmp_path / "a.npz", *fake(labels=np.array([0, 1, 2, 3, 14])), {"object": "a"})
    assert not (tmp_path / "a.npz").exists()


def test_index_and_dataset(tmp_path):
    for i, name in enumerate(["a", "b"]):
        write_shard(tmp_path / "shards" / f"{name}.npz", *fake(n=3 + i, seed=i), {"object": name})
    idx = write_index(tmp_path / "dataset" / "index.json",
                      [tmp_path / "shards" / "a.npz", tmp_path / "shards" / "b.npz"])
    assert idx["n_examples"] == 7 and read_index(tmp_path / "dataset" / "index.json")["shards"][1]["object"] == "b"
    ds = NBVDataset(tmp_path / "dataset" / "index.json")
    assert len(ds) == 7 and list(ds.objects) == ["a"] * 3 + ["b"] * 4
    x, y = ds[4]
    assert x.shape == (1, 32, 32, 32) and float(x.max()) <= 1.0
    import torch

    xb, yb = ds.batch(torch.tensor([0, 4]))
    assert xb.shape == (2, 1, 32, 32, 32)
    assert torch.equal(xb[1], x) and int(yb[1]) == int(y)


def test_a_shard_with_no_examples_round_trips(tmp_path):
    """An object whose every reconstruction ends at once gives an empty shard, not a traceback."""
    from nbv import NUM_CLASSES

    fields = {k: np.zeros(0) for k in PER_EXAMPLE}
    fields.update({k: np.zeros((0, NUM_CLASSES)) for k in PER_CLASS})
    side = write_shard(tmp_path / "e.npz", np.zeros((0, 32, 32, 32), np.uint8), fields,
                       np.full((0, 10), -1), {"object": "e"})
    assert side["n_examples"] == 0
    s = read_shard(tmp_path / "e.npz", resolution=None)
    assert s.n == 0 and s.visited.shape == (0, 10)


def test_rollout_round_trips_and_reads_as_zero_from_shards_without_it(tmp_path):
    g, f, v = fake(n=6)
    f["rollout"] = np.array([0, 0, 1, 1, 2, 0])
    write_shard(tmp_path / "a.npz", g, f, v, {"object": "a"})
    s = read_shard(tmp_path / "a.npz")
    assert s.fields["rollout"].dtype == np.int16
    np.testing.assert_array_equal(s.fields["rollout"], f["rollout"])
    # a shard written before the field existed: same arrays less "rollout", resealed
    from nbv.io import save_npz, read_json, write_json
    with np.load(tmp_path / "a.npz") as z:
        arrays = {k: z[k] for k in z.files if k != "rollout"}
    digest = save_npz(tmp_path / "old.npz", compress=True, **arrays)
    side = read_json(tmp_path / "a.json")
    write_json(tmp_path / "old.json", {**side, "sha256": digest})
    old = read_shard(tmp_path / "old.npz")
    np.testing.assert_array_equal(old.fields["rollout"], np.zeros(6, np.int16))
    f["rollout"] = np.zeros(5)
    with pytest.raises(NBVError, match="rollout"):
        write_shard(tmp_path / "b.npz", g, f, v, {"object": "a"})
