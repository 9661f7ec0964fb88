"""`python -m nbv.estimate`: reproduce_paper's expected training time (issue 32, item 6): the
arithmetic on a known step time, the paper preset's early stopping, the printing rule."""

from __future__ import annotations

import json

import pytest

from nbv import estimate
from .conftest import make_cfg


def test_estimate_multiplies_a_known_step_by_steps_epochs_and_splits(monkeypatch, tmp_path):
    cfg = make_cfg("experiment=paper")
    assert cfg.train.early_stopping == 25 and cfg.train.epochs == 500      # the cap
    assert make_cfg("experiment=quick").train.early_stopping is None
    monkeypatch.setattr(estimate, "step_seconds", lambda name, batch, steps: 0.5)
    index = tmp_path / "index.json"
    index.write_text(json.dumps({"n_examples": 10000}))
    e = estimate.estimate(cfg, threads=1, steps=1, index=index)
    n = round(10000 * 0.8 * 0.85)                                # test 0.2, validation 0.15
    assert e["examples"] == n and e["steps_per_epoch"] == -(-n // 200)
    per = 0.5 * e["steps_per_epoch"]
    assert set(e["networks"]) == {"nbvnet", "voxnet", "fc"} and e["splits"] == ["example", "object"]
    for v in e["networks"].values():
        assert v["epoch_s"] == pytest.approx(per) and v["least_s"] == pytest.approx(per * 26)
        assert v["most_s"] == pytest.approx(per * 500)
    assert e["most_s"] == pytest.approx(per * 500 * 6) and e["least_s"] == pytest.approx(per * 26 * 6)
    text = estimate.report(e, lanes=2)
    assert f"at most {per * 500 * 6 / 2 / 3600:.1f} h" in text and "2 training(s) at once" in text
    e = estimate.estimate(cfg, threads=1, index=tmp_path / "none.json")   # before the dataset
    assert e["examples"] == round(estimate.PAPER_EXAMPLES * 0.8 * 0.85)


def test_a_real_step_is_timed_and_only_reproduce_paper_prints(capsys, monkeypatch):
    assert 0 < estimate.step_seconds("fc", batch=2, steps=1) < 30
    estimate.main(["all", "--cores", "2"])
    assert capsys.readouterr().out == ""
    seen = {}
    monkeypatch.setattr(estimate, "estimate",
                        lambda cfg, threads, steps: seen.setdefault("t", threads) and {})
    monkeypatch.setattr(estimate, "report", lambda e, lanes: f"lanes {lanes}")
    estimate.main(["reproduce_paper", "--cores", "2", "--config", "threads_train=1"])
    assert seen["t"] == 1 and capsys.readouterr().out.strip() == "lanes 2"
