"""The lookahead teacher (nbv/planning/lookahead.py) against a brute-force search over every
ordered 2- (and 3-) view continuation, computed here from the unpacked visibility masks (free,
the candidate test on the first step, on every step); its 2-step coverage against the greedy
oracle's; depth 1 against the oracle; the candidate test on its first step; the names
make_planners knows."""

from itertools import permutations

import numpy as np
import pytest

from nbv.planning import LookaheadPlanner, OraclePlanner, PlannerSpec, make_planners
from nbv.recon.episode import Protocol, Reconstruction, World, WorldSpec, run_episode
from nbv.specs import plain

from .conftest import box_mesh, make_cfg

SMALL = ["experiment=quick", "sensor.width=160", "sensor.height=120", "sensor.fx=131.25",
         "sensor.fy=131.25", "viewsphere.n_initial=12", "eval.n_episodes=3", "tracking=false"]


@pytest.fixture(scope="module")
def world():
    from nbv.geometry.mesh import sample_surface

    mesh = box_mesh((0.12, 0.07, 0.04))          # unequal sides: greedy and lookahead can differ
    W = sample_surface(mesh, 0.004, seed=0)
    return World(mesh, W, WorldSpec.from_config(plain(make_cfg(*SMALL))), "slab")


def rec_after(w, episode, views):
    rec = Reconstruction(w)
    rec.perceive(w.initial_row(episode))
    for v in views:
        rec.perceive(v)
    return rec


def states(w):
    """(episode, visited) pairs: every initial view alone, after 1-3 greedy-free views, and a
    few seeded random visited sets."""
    out = []
    rng = np.random.default_rng(0)
    for e in range(w.n_episodes):
        out.append((e, []))
        views = []
        for _ in range(3):
            st = rec_after(w, e, views).state(e, True)
            views.append(OraclePlanner(False).select(st))
            out.append((e, list(views)))
        for k in (2, 5):
            out.append((e, [int(x) for x in rng.choice(w.n_classes, k, replace=False)]))
    return out


def brute(st, depth, first_ok=None, beam=None, near=None, cumulative=False):
    """Independent: unpacked boolean masks, every ordered sequence of distinct unvisited views
    (length min(depth, unvisited)); (value per first step (points covered; -1 if not a first
    step), chosen first step: the lowest index of largest value, coverage now). ``first_ok``:
    the first steps allowed; ``near`` (the world's near rows): every step must pass the
    candidate test (Candidates.valid with P_acu's near cells after the steps before it, gain > 0),
    a sequence counting up to its first step that does not. ``cumulative``: the value is the sum
    of the points covered after each of the ``depth`` steps (steps past a sequence's end keep
    its coverage)."""
    t = st.truth
    seen = np.unpackbits(t.candidates.seen, axis=1).astype(bool)
    acc = np.unpackbits(t.acc_seen).astype(bool)
    C = len(seen)
    free = [c for c in range(C) if c not in st.visited]
    gain = np.array([int((acc | seen[c]).sum() - acc.sum()) for c in range(C)])
    firsts = [c for c in free if first_ok is None or first_ok[c]]
    if beam is not None:
        firsts = sorted(firsts, key=lambda c: (-gain[c], c))[:beam]
    L = min(depth, len(free))
    value = np.full(C, -1)
    for seq in permutations(free, L):
        if seq[0] not in firsts:
            continue
        m, an = acc.copy(), t.acc_near.copy()
        total, taken = 0, 0
        for k, c in enumerate(seq):
            if near is not None and k > 0 and not (
                    t.candidates.valid(an, t.params)[c] and (m | seen[c]).sum() > m.sum()):
                break
            m |= seen[c]
            total, taken = total + int(m.sum()), taken + 1
            if near is not None:
                an = an | near[c]
        v = total + (depth - taken) * int(m.sum()) if cumulative else int(m.sum())
        value[seq[0]] = max(value[seq[0]], v)
    best = max(value)
    return value, min(c for c in range(C) if value[c] == best), int(acc.sum())


def gains_of(value, cov, depth=1):
    return np.where(value >= 0, value - depth * cov, -1)


def test_depth_2_equals_brute_force_over_all_ordered_pairs(world):
    free, first, cons = LookaheadPlanner(None), LookaheadPlanner("first"), LookaheadPlanner()
    near = world.masks.near[:world.n_classes]
    differs = 0
    for e, views in states(world):
        st = rec_after(world, e, views).state(e, True)
        value, choice, cov = brute(st, 2)
        np.testing.assert_array_equal(gains_of(value, cov), free.scores(st))
        assert free.select(st) == choice
        ok = st.truth.valid() & (st.truth.gains() > 0)
        if ok.any():
            value, choice, cov = brute(st, 2, first_ok=ok)
            np.testing.assert_array_equal(gains_of(value, cov), first.scores(st))
            assert first.select(st) == choice
            value, choice, cov = brute(st, 2, first_ok=ok, near=near)
            np.testing.assert_array_equal(gains_of(value, cov), cons.scores(st))
            assert cons.select(st) == choice
        differs += free.select(st) != OraclePlanner(False).select(st)
        differs += cons.select(st) != OraclePlanner(True).select(st)
    assert cons.fallbacks == first.fallbacks == 0
    assert differs > 0          # the states are not ones where greedy already looks ahead


def test_the_sum_objective_equals_brute_force(world):
    """``_sum``: the first step of the continuation with the largest sum of coverages after each
    step (depth 2 and 3; free, first-step and every-step tests), as the brute force finds it."""
    near = world.masks.near[:world.n_classes]
    differs = 0
    for e, views in states(world)[::2]:
        st = rec_after(world, e, views).state(e, True)
        ok = st.truth.valid() & (st.truth.gains() > 0)
        for depth in (2, 3):
            cases = [(LookaheadPlanner(None, depth=depth, objective="sum"), {})]
            if ok.any():
                cases += [(LookaheadPlanner("first", depth=depth, objective="sum"),
                           dict(first_ok=ok)),
                          (LookaheadPlanner("all", depth=depth, objective="sum"),
                           dict(first_ok=ok, near=near))]
            for p, kw in cases:
                value, choice, cov = brute(st, depth, cumulative=True, **kw)
                np.testing.assert_array_equal(gains_of(value, cov, depth), p.scores(st))
                assert p.select(st) == choice
            differs += LookaheadPlanner(None, depth=depth, objective="sum").select(st) != \
                LookaheadPlanner(None, depth=depth).select(st)
    assert LookaheadPlanner(None, objective="sum").name == "lookahead_free_sum"
    assert differs > 0          # the objective changes some choices


def test_depth_3_and_a_beam_equal_brute_force(world):
    near = world.masks.near[:world.n_classes]
    for e, views in states(world)[::3]:
        st = rec_after(world, e, views).state(e, True)
        value, choice, cov = brute(st, 3)
        p = LookaheadPlanner(None, depth=3)
        np.testing.assert_array_equal(gains_of(value, cov), p.scores(st))
        assert p.select(st) == choice
        ok = st.truth.valid() & (st.truth.gains() > 0)
        value, choice, cov = brute(st, 3, first_ok=ok, near=near)
        p = LookaheadPlanner("all", depth=3)
        np.testing.assert_array_equal(gains_of(value, cov), p.scores(st))
        assert p.select(st) == choice
        for k in (1, 4):
            value, choice, cov = brute(st, 2, beam=k)
            p = LookaheadPlanner(None, beam=k)
            np.testing.assert_array_equal(gains_of(value, cov), p.scores(st))
            assert p.select(st) == choice
            value, choice, cov = brute(st, 2, first_ok=ok, beam=k, near=near)
            p = LookaheadPlanner("all", beam=k)
            np.testing.assert_array_equal(gains_of(value, cov), p.scores(st))
            assert p.select(st) == choice


def test_two_step_coverage_at_least_the_greedy_oracles(world):
    """The lookahead's 2-step coverage >= the greedy oracle's (constrained: where the greedy
    pair is one the teacher may plan), and it is what its first step and the best second reach."""
    for constrain in (None, "first", "all"):
        la, gr = LookaheadPlanner(constrain), OraclePlanner(constrain is not None)
        second = OraclePlanner(constrain == "all")
        strictly = 0
        for e, views in states(world):
            rec = rec_after(world, e, views)
            st = rec.state(e, True)
            if constrain and not (st.truth.valid() & (st.truth.gains() > 0)).any():
                continue
            a = la.select(st)
            two_la = rec.coverage + la.scores(st)[a] / world.n_ref
            g1 = gr.select(st)
            r2 = rec_after(world, e, views + [g1])
            st2 = r2.state(e, True, unvisited_only=True)
            g2 = gr.select(st2)
            r2.perceive(g2)
            if constrain == "all" and not (st2.truth.valid()[g2] and st2.truth.gains()[g2] > 0):
                continue            # greedy's second step failed the test (its fallback)
            assert two_la >= r2.coverage - 1e-12, (constrain, e, views)
            strictly += two_la > r2.coverage + 1e-12
            # the lookahead's value is reached: its first step, then the best second one
            r3 = rec_after(world, e, views + [a])
            st3 = r3.state(e, True)
            if constrain != "all" or (st3.truth.valid() & (st3.truth.gains() > 0)).any():
                r3.perceive(second.select(st3))
            assert r3.coverage == pytest.approx(two_la, abs=1e-12)
        # (on this box the fully constrained teacher ties greedy's 2-step coverage everywhere)
        assert strictly > 0 or constrain == "all", constrain


def test_depth_1_is_the_greedy_oracle(world):
    for constraints in (None, "first", "all"):
        la, gr = LookaheadPlanner(constraints, depth=1), OraclePlanner(constraints is not None)
        for e, views in states(world):
            st = rec_after(world, e, views).state(e, True)
            free = [c for c in range(world.n_classes) if c not in views]
            if st.truth.gains()[free].max() > 0:
                assert la.select(st) == gr.select(st), (constraints, e, views)


def test_the_constrained_first_step_passes_the_candidate_test(world):
    ps = [LookaheadPlanner(c, depth=d, beam=b) for c in ("all", "first") for d, b in
          ((2, None), (3, 6))]
    tested = 0
    for e, views in states(world):
        st = rec_after(world, e, views).state(e, True)
        ok = st.truth.valid() & (st.truth.gains() > 0)
        for p in ps:
            a = p.select(st)
            assert a not in views
            if ok.any():
                assert ok[a]
                tested += 1
    assert tested > 0
    # a test nothing passes: the free teacher's choice, counted
    strict = LookaheadPlanner()
    st = rec_after(world, 0, []).state(0, True)
    st.truth.params = type(st.truth.params)(**{**vars(st.truth.params), "min_keypoints": 10 ** 6})
    assert strict.select(st) == LookaheadPlanner(None).select(st) and strict.fallbacks == 1


def test_make_planners_names_and_an_episode(world):
    ps = make_planners(PlannerSpec(("oracle", "lookahead", "lookahead_free", "lookahead_d3_b5",
                                    "lookahead_free_b4", "lookahead_first_d3")), None)
    got = [(p.name, getattr(p, "constrain", "-"), getattr(p, "depth", None),
            getattr(p, "beam", None)) for p in ps]
    assert got == [("oracle", "-", None, None), ("lookahead", "all", 2, None),
                   ("lookahead_free", None, 2, None), ("lookahead_d3_b5", "all", 3, 5),
                   ("lookahead_free_b4", None, 2, 4), ("lookahead_first_d3", "first", 3, None)]
    for p in ps[1:3]:
        ep = run_episode(world, p, 0, Protocol("budget", budget=4))
        assert len(ep.views) == 5 and len(set(ep.views[1:])) == 4
        assert ep.coverage == sorted(ep.coverage)


def test_teacher_values_are_the_free_sum_teachers_scores(world):
    """oracle.teacher's class_value (teacher_values over the oracle's own masks) equals the
    lookahead_free_sum planner's scores at the same states, and only free teachers are taken."""
    from nbv.planning.lookahead import teacher_values
    from nbv.io import NBVError

    for name, p in (("lookahead_free_sum", LookaheadPlanner(None, objective="sum")),
                    ("lookahead_free_d3_sum", LookaheadPlanner(None, depth=3, objective="sum")),
                    ("lookahead_free", LookaheadPlanner(None))):
        for e, views in states(world)[::3]:
            st = rec_after(world, e, views).state(e, True)
            got = teacher_values(name, st.truth.candidates.seen, st.truth.acc_seen, st.visited)
            np.testing.assert_array_equal(got, p.scores(st))
    for bad in ("lookahead", "lookahead_free_b4", "oracle_free"):
        with pytest.raises(NBVError, match=f"oracle.teacher='{bad}'"):
            teacher_values(bad, st.truth.candidates.seen, st.truth.acc_seen, st.visited)


def test_the_oracle_saves_the_teachers_values_and_training_reads_them(world, tmp_path):
    """With oracle.teacher, every saved state keeps the teacher's value of each class (a fraction
    of the reference, -1 for a visited class), recomputed here from the view masks of the
    state's visited rows; the shard round-trips it; soft targets with
    train.soft_candidates=teacher are the tempered distribution over those values; a shard
    without them is refused by name."""
    import dataclasses

    from nbv.io import NBVError
    from nbv.learn.dataset import NBVDataset, soft_targets
    from nbv.planning.lookahead import teacher_values
    from nbv.recon.oracle import run_oracle
    from nbv.shards import PER_CLASS, PER_EXAMPLE, read_shard, write_shard

    p = dataclasses.replace(world.params, teacher="lookahead_free_sum", explore=0)
    inputs = world.truth.inputs(world.codes, world.spec)
    C = world.n_classes
    res = run_oracle(inputs, list(range(C, C + 4)), p)
    plain = run_oracle(inputs, list(range(C, C + 4)), dataclasses.replace(p, teacher=None))
    assert [e.label for e in res.examples] == [e.label for e in plain.examples]
    assert all(e.class_value is None for e in plain.examples) and res.examples
    seen, ref = inputs.masks.seen, inputs.ref
    for e in res.examples:
        acc = np.zeros_like(ref)
        for row in e.visited:
            acc |= seen[row] & ref
        classes = [v for v in e.visited if v < C]
        want = teacher_values("lookahead_free_sum", inputs.cand.seen, acc, classes)
        want = np.where(want >= 0, want / inputs.n_ref, -1.0).astype(np.float32)
        np.testing.assert_array_equal(e.class_value, want)
        assert (e.class_value[classes] == -1).all() and (np.delete(e.class_value, classes) >= 0).all()
        free = np.delete(np.arange(C), classes)
        assert (e.class_value[free] >= e.class_gain[free] - 1e-6).all()   # the first step counts
    # the shard keeps them; the dataset's teacher targets are soft_targets over them
    n = len(res.examples)
    fields = {k: np.zeros(n, dt) for k, dt in PER_EXAMPLE.items()}
    fields["labels"] = np.array([e.label for e in res.examples])
    fields.update({k: np.stack([getattr(e, k) for e in res.examples]) for k in PER_CLASS})
    grids = np.stack([e.grid for e in res.examples])
    write_shard(tmp_path / "a.npz", grids, fields, -np.ones((n, 3)), {"object": "a"})
    fields["class_value"] = np.stack([e.class_value for e in res.examples])
    write_shard(tmp_path / "b.npz", grids, fields, -np.ones((n, 3)), {"object": "b"})
    assert "class_value" not in read_shard(tmp_path / "a.npz").fields
    np.testing.assert_array_equal(read_shard(tmp_path / "b.npz").fields["class_value"],
                                  fields["class_value"])
    d = NBVDataset([tmp_path / "b.npz"], target="soft", temperature=0.25, candidates="teacher")
    v = fields["class_value"]
    np.testing.assert_allclose(d.soft.numpy(), soft_targets(v, v >= 0, 0.25), rtol=0, atol=0)
    with pytest.raises(NBVError, match="a.npz has no teacher values"):
        NBVDataset([tmp_path / "a.npz"], target="soft", candidates="teacher")
