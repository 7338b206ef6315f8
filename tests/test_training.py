"""TDNN training: scenario generator, split by scenario, windows, deterministic training, numpy == torch."""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import asdict

import numpy as np
import pytest

from trfcd.estimation.tdnn import input_layout, odd_columns
from trfcd.training import dataset as ds
from trfcd.training import fusion_select as fsel
from trfcd.training import threshold as th

torch = pytest.importorskip("torch")
from trfcd.training import train as tr  # noqa: E402


def _feature(name: str, n: int, mu: float, alpha_amp: float, rng: np.random.Generator) -> ds.ScenarioFeatures:
    """A synthetic chain output: a steer ramp into a Dugoff-like saturating tire at friction mu."""
    a = np.linspace(0.0, alpha_amp, n)[:, None] * np.array([1.0, 0.8, 0.6, 0.5])
    ca_fz = 15.0  # C_alpha / Fz, 1/rad
    lam = mu / (2 * ca_fz * np.maximum(np.abs(np.tan(a)), 1e-9))
    f = np.where(lam < 1, (2 - lam) * lam, 1.0)
    fyfz = -ca_fz * np.tan(a) * f + 0.002 * rng.standard_normal(a.shape)
    return ds.ScenarioFeatures(
        name=name,
        fy_fz=fyfz,
        alpha=a,
        mu=np.full((n, 4), mu),
        fz=3000.0
        + 400.0 * np.array([-1.0, 1.0, -0.5, 0.5]) * a / max(alpha_amp, 1e-9)
        + 20 * rng.standard_normal(a.shape),
        valid=np.ones(n, dtype=bool),
    )


PAPER = ("fy_fz", "alpha")
EXTENDED = ds.DatasetRecipe().inputs  # the shipped model's blocks: + Fz now, the axle partner's Fy/Fz, alpha, Fz


def _tiny_dataset(n_scen: int = 20, seed: int = 0, inputs: tuple[str, ...] = PAPER) -> ds.Dataset:
    rng = np.random.default_rng(seed)
    recipe = ds.DatasetRecipe(n_scenarios=n_scen, taps=10, stride=2, seed=seed, inputs=inputs)
    feats = [
        _feature(f"s{i}", 200, float(rng.choice(ds.MU_GRID)), float(rng.uniform(0.05, 0.15)), rng)
        for i in range(n_scen)
    ]
    splits = ds.split_scenarios(n_scen, recipe.fractions, seed)
    return ds.windows_from_features(feats, recipe, splits)


def test_split_is_by_scenario_with_the_right_fractions():
    s = ds.split_scenarios(200, (0.7, 0.15, 0.15), seed=3)
    assert np.bincount(s, minlength=3).tolist() == [140, 30, 30]
    assert np.array_equal(s, ds.split_scenarios(200, (0.7, 0.15, 0.15), seed=3))
    data = _tiny_dataset()
    for k in range(3):
        scen_in_split = set(np.unique(data.scenario[data.split == k]))
        for j in range(3):
            if j != k:
                assert scen_in_split.isdisjoint(set(np.unique(data.scenario[data.split == j])))
    # every window's split is its scenario's split
    assert np.array_equal(data.split, data.scenario_splits[data.scenario])


def test_windows_follow_the_runtime_gate_and_mirror():
    rng = np.random.default_rng(1)
    f = _feature("a", 120, 0.8, 0.1, rng)
    recipe = ds.DatasetRecipe(taps=10, stride=1, alpha_threshold_rad=math.radians(1.0))
    k, w = ds.window_indices(f, recipe.taps, recipe.stride, recipe.alpha_threshold_rad, recipe.alpha_max_rad)
    for kk, ww in zip(k, w):
        assert np.abs(f.alpha[kk - recipe.taps + 1 : kk + 1, ww]).max() > recipe.alpha_threshold_rad
    assert k.min() >= recipe.taps - 1
    data = ds.windows_from_features([f], ds.DatasetRecipe(**{**recipe.__dict__, "inputs": PAPER}), np.zeros(1))
    half = data.y.size // 2
    # window layout: [Fy/Fz oldest..newest, alpha oldest..newest]; the newest tap is the gated cycle
    assert np.allclose(data.x[:half, recipe.taps - 1], f.fy_fz[k, w])
    assert np.allclose(data.x[:half, -1], f.alpha[k, w])
    assert np.allclose(data.x[half:], -data.x[:half]) and np.allclose(data.y[half:], data.y[:half])
    # the extended layout: the blocks in order; the partner is the other wheel of the axle; the mirror image
    # flips Fy/Fz and alpha (own and partner) but not the loads, and swaps the wheels
    ext = ds.windows_from_features([f], recipe, np.zeros(1, dtype=int))
    assert recipe.inputs == EXTENDED
    cols = dict(input_layout(recipe.inputs, recipe.taps))
    assert ext.x.shape[1] == 4 * recipe.taps + 2 and ext.y.size == data.y.size
    assert np.allclose(ext.x[:half, cols["fz"]][:, 0], f.fz[k, w])
    assert np.allclose(ext.x[:half, cols["fz_partner"]][:, 0], f.fz[k, w ^ 1])
    assert np.allclose(ext.x[:half, cols["fy_fz_partner"]][:, -1], f.fy_fz[k, w ^ 1])
    assert np.allclose(ext.x[:half, cols["alpha_partner"]][:, -1], f.alpha[k, w ^ 1])
    odd = odd_columns(recipe.inputs, recipe.taps)
    assert np.allclose(ext.x[half:, odd], -ext.x[:half, odd]) and np.allclose(ext.x[half:, ~odd], ext.x[:half, ~odd])
    assert np.array_equal(ext.wheel[half:], ext.wheel[:half] ^ 1)
    # an observer reset inside a window drops it
    f.valid[60] = False
    k2, _ = ds.window_indices(f, recipe.taps, recipe.stride, recipe.alpha_threshold_rad, recipe.alpha_max_rad)
    assert not np.any((k2 >= 60) & (k2 < 60 + recipe.taps))


def test_generator_is_deterministic_and_never_uses_the_paper_scenarios():
    recipe = ds.DatasetRecipe(n_scenarios=40, seed=5)
    a = ds.generate_plans(recipe)
    b = ds.generate_plans(recipe)
    assert a == b
    names = {p["name"] for p in a}
    assert not names & set(ds.EVALUATION_SCENARIOS)
    mus = np.array([m for p in a for sched in p["mu"] for _, m in sched])
    assert mus.min() >= 0.3 - 1e-9 and mus.max() <= 1.2 + 1e-9
    assert np.unique(np.round(mus, 1)).size >= 8  # the grid is covered
    kinds = {p["kind"] for p in a}
    assert len(kinds) >= 5
    # both turn directions
    signs = {np.sign(sum(d for _, d in p["steer_table"])) for p in a if p["kind"] == "constant"}
    assert {-1.0, 1.0} <= signs


def test_a_recipe_for_another_car_perturbs_that_car(tmp_path):
    from trfcd.params import DEFAULT_VEHICLE_FILE

    text = DEFAULT_VEHICLE_FILE.read_text()
    assert "mass_kg = 1100.0" in text and "stiffness_c1 = 15.0" in text and "b_m = 1.9" in text
    car = tmp_path / "car.toml"
    car.write_text(
        text.replace("mass_kg = 1100.0", "mass_kg = 1500.0")
        .replace("stiffness_c1 = 15.0", "stiffness_c1 = 18.0")
        .replace("b_m = 1.9", "b_m = 2.4")
    )
    default = ds.generate_plans(ds.DatasetRecipe(n_scenarios=30, seed=2))
    other = ds.generate_plans(ds.DatasetRecipe(n_scenarios=30, seed=2, vehicle_file=str(car)))
    n_tires, steer = 0, []
    for pd, po in zip(default, other):
        assert pd["kind"] == po["kind"] and pd["mu"] == po["mu"]  # the same draws
        assert po["vehicle"]["body"]["mass_kg"] == pytest.approx(pd["vehicle"]["body"]["mass_kg"] * 1500 / 1100)
        if "stiffness_c1" in po["vehicle"].get("tire", {}).get("lateral", {}):  # a perturbed tire
            n_tires += 1
            k = po["vehicle"]["tire"]["lateral"]["stiffness_c1"] / pd["vehicle"]["tire"]["lateral"]["stiffness_c1"]
            assert k == pytest.approx(18.0 / 15.0)
        if pd["kind"] == "constant":
            steer.append([max(abs(d) for _, d in p["steer_table"]) for p in (pd, po)])
    steer = np.array(steer)  # the same lateral demand needs more steer on the longer wheelbase (up to the cap)
    assert (steer[:, 1] >= steer[:, 0]).all() and (steer[:, 1] > steer[:, 0]).sum() >= 3
    assert n_tires >= 5
    # the cache entry is named by the car's parameters, not by where its file lies or what its comments say
    moved = tmp_path / "moved.toml"
    moved.write_text("# the same car, another file, one more comment\n" + car.read_text())
    key = ds.DatasetRecipe(vehicle_file=str(car)).key()
    assert key == ds.DatasetRecipe(vehicle_file=str(moved)).key() != ds.DatasetRecipe().key()


def test_tire_spread_widens_the_same_tires_and_keeps_the_default_recipe():
    # the Magic Formula tires alone: the spread perturbs their C, E and c1 (the other kinds are drawn apart)
    base = ds.DatasetRecipe(n_scenarios=40, seed=3, stiffness_mu_share=0.0, brush_share=0.0)
    wide = dataclasses.replace(base, tire_spread=2.0)
    assert base.key() == dataclasses.replace(base, tire_spread=1.0).key()
    assert wide.key() != base.key()
    a, b = ds.generate_plans(base), ds.generate_plans(wide)
    nominal = {"C": 1.30, "E": -0.5, "stiffness_c1": 15.0}
    relative = {"C": True, "E": False, "stiffness_c1": True}
    n_tires = 0
    for pa, pb in zip(a, b):
        # the same scenario (manoeuvre, speed, road, body), only the tire's departure from the data sheet doubled
        for key in ("kind", "speed_m_s", "steer_table", "mu", "seed"):
            assert pa[key] == pb[key]
        assert pa["vehicle"]["body"] == pb["vehicle"]["body"]
        assert ("tire" in pa["vehicle"]) == ("tire" in pb["vehicle"])
        if "tire" not in pa["vehicle"]:
            continue
        n_tires += 1
        for name, nom in nominal.items():
            da, db = pa["vehicle"]["tire"]["lateral"][name] - nom, pb["vehicle"]["tire"]["lateral"][name] - nom
            tol = 2e-4 * (nom if relative[name] else 1.0)  # each factor is rounded to 4 decimals
            assert db == pytest.approx(2.0 * da, abs=tol)
            half = ds.TIRE_SPREAD[name] * 2.0 * (abs(nom) if relative[name] else 1.0)
            assert abs(db) <= half + tol
    assert n_tires >= 10


def test_speed_changes_keep_the_scenarios_and_the_default_recipe():
    scenario = pytest.importorskip("sim_bridge.scenario")
    base = ds.DatasetRecipe(n_scenarios=60, seed=4)
    assert base.key() == ds.DatasetRecipe(n_scenarios=60, seed=4, speed_change_share=0.0).key()
    changed = ds.DatasetRecipe(n_scenarios=60, seed=4, speed_change_share=0.5)
    assert changed.key() != base.key()
    a, b = ds.generate_plans(base), ds.generate_plans(changed)
    kinds = {"brake": 0, "accelerate": 0}
    for pa, pb in zip(a, b):
        assert "speed_table" not in pa  # the default drives at one set speed, as before the knob
        assert {k: v for k, v in pb.items() if k not in ("speed_table", "speed_change")} == pa
        if "speed_table" not in pb:
            continue
        kinds[pb["speed_change"]] += 1
        pts = np.array(pb["speed_table"])
        v0, v1 = pts[0, 1], pts[-1, 1]
        assert pts[0, 0] == 0.0 and v0 == pa["speed_m_s"] and pts[-1, 0] <= pb["duration_s"]
        if pb["speed_change"] == "brake":
            assert 0.45 * v0 - 0.01 <= v1 < v0
        else:
            assert v0 < v1 <= min(1.5 * v0, base.speed_range_m_s[1]) + 0.01
        rate = abs(v1 - v0) / (pts[2, 0] - pts[1, 0])
        assert 0.9 <= rate <= 4.1  # m/s^2, up to the rounding of the times
        s = scenario.scenario_from_dict(ds.to_sim_dict(pb), name=pb["name"])
        assert s.set_speed_at(np.array([0.0, pb["duration_s"]])).tolist() == pytest.approx([v0, v1], abs=1e-9)
    # about half change speed, most of them braking
    assert 18 <= kinds["brake"] + kinds["accelerate"] <= 42 and kinds["brake"] > kinds["accelerate"] > 0


@pytest.mark.parametrize(
    ("knob", "key", "valid"),
    [
        ("stiffness_mu_share", "stiffness_mu_exponent", lambda p: ds.STIFFNESS_MU_EXPONENT_RANGE[0] <= p <= 1.0),
        ("brush_share", "model", lambda m: m == "brush"),
    ],
)
def test_other_tires_keep_the_scenarios_and_the_default_recipe(knob, key, valid):
    """--stiffness-mu-share S puts S of the scenarios on a tire whose cornering stiffness follows mu (p 0.3-1),
    --brush-share S on a brush-model tire; everything else of every scenario, and the default recipe's cache key,
    stay as they were."""
    scenario = pytest.importorskip("sim_bridge.scenario")
    base = ds.DatasetRecipe(n_scenarios=60, seed=4, stiffness_mu_share=0.0, brush_share=0.0)  # the Magic Formula's
    assert base.key() == ds.DatasetRecipe(**{**asdict(base), knob: 0.0}).key()
    other = ds.DatasetRecipe(**{**asdict(base), knob: 0.5})
    assert other.key() != base.key()
    n_other = 0
    for pa, pb in zip(ds.generate_plans(base), ds.generate_plans(other)):
        assert key not in str(pa["vehicle"])
        lat = pb["vehicle"].get("tire", {}).get("lateral", {})
        value = lat.pop(key, None)
        if not lat:  # the tire was the data sheet's: only the key was added
            pb["vehicle"].pop("tire", None)
        assert pb == pa
        if value is not None:
            n_other += 1
            assert valid(value)
            lat[key] = value
            pb["vehicle"].setdefault("tire", {})["lateral"] = lat
            s = scenario.scenario_from_dict(ds.to_sim_dict(pb), name=pb["name"])
            assert getattr(s.vehicle().tire.lateral, key) == value
    assert 18 <= n_other <= 42


def test_relaxation_share_draws_the_tires_lag_and_keeps_the_rest():
    """--relaxation-share S gives S of the scenarios a lateral relaxation length drawn log-uniform in
    RELAXATION_RANGE_M; everything else of every scenario, and the default recipe's cache key, stay as they were,
    and the simulator builds the drawn length."""
    scenario = pytest.importorskip("sim_bridge.scenario")
    base = ds.DatasetRecipe(n_scenarios=80, seed=5)
    assert base.key() == dataclasses.replace(base, relaxation_share=0.0).key()
    other = dataclasses.replace(base, relaxation_share=0.5)
    assert other.key() != base.key()
    lengths = []
    for pa, pb in zip(ds.generate_plans(base), ds.generate_plans(other)):
        assert "relaxation_length_lat_m" not in str(pa["vehicle"])
        tire = pb["vehicle"].get("tire", {})
        value = tire.pop("relaxation_length_lat_m", None)
        if not tire:  # the tire was the data sheet's: only the length was added
            pb["vehicle"].pop("tire", None)
        assert pb == pa
        if value is not None:
            lengths.append(value)
            tire["relaxation_length_lat_m"] = value
            pb["vehicle"]["tire"] = tire
            s = scenario.scenario_from_dict(ds.to_sim_dict(pb), name=pb["name"])
            assert s.vehicle().tire.relaxation_length_lat_m == value
    lo, hi = ds.RELAXATION_RANGE_M
    assert 25 <= len(lengths) <= 55
    assert all(lo - 1e-4 <= v <= hi + 1e-4 for v in lengths)
    # log-uniform: about as many below the range's geometric middle as above it
    mid = math.sqrt(lo * hi)
    assert 0.25 <= np.mean(np.array(lengths) < mid) <= 0.75


def test_generated_scenarios_are_valid_simulator_input():
    scenario = pytest.importorskip("sim_bridge.scenario")
    for seed in (0, 2, 3):
        for p in ds.generate_plans(ds.DatasetRecipe(n_scenarios=60, seed=seed)):
            s = scenario.scenario_from_dict(ds.to_sim_dict(p), name=p["name"])
            assert s.duration_s == p["duration_s"]
            for sched in s.mu:
                assert all(b[0] - a[0] >= 0.5 for a, b in itertools.pairwise(sched))


def _cfg(**kw) -> tr.TrainConfig:
    base = {"hidden": 8, "seed": 4, "threads": 1, "adam_epochs": 3, "adam_batch": 64, "lbfgs_iters": 15}
    base.update(kw)
    return tr.TrainConfig(**base)


def test_tiny_training_is_deterministic_and_learns():
    data = _tiny_dataset()
    w1, h1 = tr.train_network(data.x, data.y, data.split, _cfg(), progress=False)
    w2, _ = tr.train_network(data.x, data.y, data.split, _cfg(), progress=False)
    assert np.array_equal(w1.w1, w2.w1) and np.array_equal(w1.w2, w2.w2) and w1.b2 == w2.b2
    fit = tr.evaluate_fit(w1, data)
    baseline = float(np.var(data.y[data.split == 2]))
    assert fit["test"]["mse"] < 0.5 * baseline  # better than predicting the mean
    w3, _ = tr.train_network(data.x, data.y, data.split, _cfg(seed=5), progress=False)
    assert not np.array_equal(w1.w1, w3.w1)
    assert h1["stop_reason"] in ("iterations", "validation patience", "time budget")


def test_float32_training_is_deterministic_learns_and_exports_float64():
    data = _tiny_dataset()
    w32, _ = tr.train_network(data.x, data.y, data.split, _cfg(precision="float32"), progress=False)
    again, _ = tr.train_network(data.x, data.y, data.split, _cfg(precision="float32"), progress=False)
    assert np.array_equal(w32.w1, again.w1) and w32.b2 == again.b2
    assert w32.w1.dtype == np.float64 and w32.b1.dtype == np.float64 and w32.w2.dtype == np.float64
    w64, _ = tr.train_network(data.x, data.y, data.split, _cfg(precision="float64"), progress=False)
    mse32, mse64 = (tr.evaluate_fit(w, data)["test"]["mse"] for w in (w32, w64))
    assert mse32 < 0.5 * float(np.var(data.y[data.split == 2])) and mse32 < 1.5 * mse64
    with pytest.raises(ValueError, match="precision"):
        tr.TrainConfig(precision="float16")


def test_init_seed_seeds_the_optimiser_alone():
    """--init-seed changes the optimiser's seed and leaves the data recipe's (--seed) as it is."""
    import argparse

    parser = argparse.ArgumentParser()
    tr.add_arguments(parser)
    from trfcd.training.dataset import DatasetRecipe

    assert tr.recipe_from_args(parser.parse_args([])) == DatasetRecipe()  # the CLI's default is the shipped recipe
    args = parser.parse_args(["--seed", "3"])
    assert tr.train_config(args).seed == 3
    assert tr.recipe_from_args(args).seed == 3
    args = parser.parse_args(["--seed", "3", "--init-seed", "7"])
    assert tr.train_config(args).seed == 7 and tr.recipe_from_args(args).seed == 3
    assert tr.recipe_from_args(parser.parse_args(["--stiffness-mu-share", "0.3"])).stiffness_mu_share == 0.3
    assert tr.recipe_from_args(parser.parse_args(["--brush-share", "0.25"])).brush_share == 0.25
    with pytest.raises(SystemExit):  # a share outside 0-1 is an argument error, not a recipe
        parser.parse_args(["--stiffness-mu-share", "1.5"])


def test_limit_weight_weighs_the_windows_near_the_limit():
    import argparse

    data = _tiny_dataset()
    data.sat = np.linspace(0.0, 1.2, data.y.size)
    data.sat[:3] = np.nan  # a window without the truth's saturation counts as below the limit
    assert tr.loss_weights(data, 1.0) is data.weight
    w = tr.loss_weights(data, 3.0)
    near = data.sat >= tr.LIMIT_SATURATION
    assert near.any() and (~near).any()
    assert np.all(w[near] == 3.0) and np.all(w[~near] == 1.0)
    parser = argparse.ArgumentParser()
    tr.add_arguments(parser)
    assert tr.train_config(parser.parse_args([])).limit_weight == 1.0  # the shipped training: all windows alike
    assert tr.train_config(parser.parse_args(["--limit-weight", "2.5"])).limit_weight == 2.5
    with pytest.raises(SystemExit):
        parser.parse_args(["--limit-weight", "0"])
    with pytest.raises(ValueError, match="limit_weight"):
        tr.TrainConfig(limit_weight=-1.0)


def test_patience_counts_only_after_the_minimum_lbfgs_steps():
    """A validation mse that stalls right after the warm start does not end the training before min_lbfgs_steps."""
    data = _tiny_dataset()
    _, h = tr.train_network(
        data.x, data.y, data.split, _cfg(patience=1, min_lbfgs_steps=1, lbfgs_iters=40), progress=False
    )
    assert h["stop_reason"] == "validation patience" and h["lbfgs_steps_run"] < 12  # stalls early on this data
    _, h = tr.train_network(
        data.x, data.y, data.split, _cfg(patience=1, min_lbfgs_steps=12, lbfgs_iters=40), progress=False
    )
    assert h["lbfgs_steps_run"] >= 12


def test_full_batch_loss_equals_autograd():
    """The hand-written L-BFGS loss and gradient equal autograd's on the same weighted, decayed loss."""
    torch = pytest.importorskip("torch")
    gen = torch.Generator().manual_seed(2)
    n, n_in, hidden, lam = 300, 12, 7, 1e-3
    x = torch.randn(n, n_in, dtype=torch.float64, generator=gen)
    y = torch.randn(n, dtype=torch.float64, generator=gen)
    w = torch.rand(n, dtype=torch.float64, generator=gen) + 0.5
    model = torch.nn.Sequential(
        torch.nn.Linear(n_in, hidden, dtype=torch.float64),
        torch.nn.Tanh(),
        torch.nn.Linear(hidden, 1, dtype=torch.float64),
    )
    out = model(x).squeeze(-1)
    ref = torch.sum(w * (out - y) ** 2) / torch.sum(w) + lam * (
        model[0].weight.pow(2).sum() + model[2].weight.pow(2).sum()
    )
    ref.backward()
    ref_grads = [p.grad.clone() for p in model.parameters()]
    for p in model.parameters():
        p.grad = None
    loss = tr.FullBatchLoss(model, x, y, w, lam)()
    assert abs(float(loss) - float(ref.detach())) < 1e-12
    for p, g in zip(model.parameters(), ref_grads):
        assert p.grad.shape == p.shape
        assert torch.max(torch.abs(p.grad - g)) < 1e-12
    assert float(torch.max(torch.abs(ref_grads[0]))) > 1e-3  # a real gradient, not a vanishing one


def test_full_batch_loss_float32_is_repeatable_and_leaves_its_inputs():
    """In float32 (the shipped precision) the numpy closure gives the same bits on every call at a fixed BLAS thread
    count (the training's determinism rests on it), agrees with float32 autograd to float32 rounding, and does not
    write into the weights or the data it was given."""
    torch = pytest.importorskip("torch")
    gen = torch.Generator().manual_seed(3)
    n, n_in, hidden = 5000, 30, 9
    x = torch.randn(n, n_in, generator=gen)
    y = torch.randn(n, generator=gen)
    w = torch.rand(n, generator=gen) + 0.5
    model = torch.nn.Sequential(torch.nn.Linear(n_in, hidden), torch.nn.Tanh(), torch.nn.Linear(hidden, 1))
    x0, w1_0 = x.clone(), model[0].weight.detach().clone()
    limits = tr._blas_threads(2)
    try:
        fb = tr.FullBatchLoss(model, x, y, w, 1e-4)
        first = float(fb())
        grads = [p.grad.clone() for p in model.parameters()]
        again = float(fb())
        assert again == first
        assert all(torch.equal(p.grad, g) for p, g in zip(model.parameters(), grads))
    finally:
        limits.restore_original_limits()
    assert torch.equal(x, x0) and torch.equal(model[0].weight.detach(), w1_0)
    assert all(p.grad.dtype == torch.float32 for p in model.parameters())
    for p in model.parameters():
        p.grad = None
    out = model(x).squeeze(-1)
    ref = torch.sum(w * (out - y) ** 2) / torch.sum(w) + 1e-4 * (
        model[0].weight.pow(2).sum() + model[2].weight.pow(2).sum()
    )
    ref.backward()
    assert abs(first - float(ref.detach())) < 1e-5 * abs(first)
    for p, g in zip(model.parameters(), grads):
        assert torch.max(torch.abs(p.grad - g)) < 1e-4 * torch.max(torch.abs(p.grad))


@pytest.mark.parametrize("inputs", [PAPER, EXTENDED], ids=["paper", "extended"])
@pytest.mark.parametrize("canonical", [False, True])
def test_runtime_numpy_equals_torch(canonical, inputs):
    """The exported TdnnModel (the daemon's numpy path) equals the torch network to 1e-6 on real-shaped windows."""
    from trfcd.training.export import to_model

    data = _tiny_dataset(seed=1, inputs=inputs)
    net, _ = tr.train_network(
        data.x, data.y, data.split, _cfg(), progress=False, sign_canonical=canonical, inputs=inputs
    )
    T = net.taps
    assert T == 10 and net.inputs == inputs
    dom = {"fyfz": [-2.0, 2.0], "alpha": [-0.3, 0.3]}
    model = to_model(net, dom)
    ref = tr.torch_predict(net, data.x)
    assert np.max(np.abs(model.predict_x(data.x) - ref)) < 1e-6
    assert np.max(np.abs(tr.predict_numpy(net, data.x) - ref)) < 1e-9
    if inputs == PAPER:
        assert np.max(np.abs(model.predict_batch(data.x[:, :T], data.x[:, T:]) - ref)) < 1e-6
    # the per-cycle path: the four wheels of one cycle, as the estimator's ring holds them
    rng = np.random.default_rng(3)
    f = _feature("c", 60, 0.7, 0.12, rng)
    k = np.full(4, 55)
    idx = k[:, None] + np.arange(-T + 1, 1)[None, :]
    x4 = ds.window_inputs(f, k, idx, np.arange(4), inputs)
    got = model.predict(f.fy_fz[idx[0]].T.copy(), f.alpha[idx[0]].T.copy(), None, f.fz[55].copy())
    assert np.max(np.abs(got - tr.torch_predict(net, x4))) < 1e-6
    if canonical:  # a mirrored window gives the same mu
        odd = odd_columns(inputs, T)
        assert np.allclose(tr.torch_predict(net, np.where(odd, -data.x[:50], data.x[:50])), ref[:50], atol=1e-12)


def test_export_roundtrip_through_the_npz(tmp_path):
    from trfcd.estimation.tdnn import TdnnModel
    from trfcd.training.export import read_card, write_model

    data = _tiny_dataset(seed=2, inputs=EXTENDED)
    net, _ = tr.train_network(data.x, data.y, data.split, _cfg(), progress=False, sign_canonical=True, inputs=EXTENDED)
    path = tmp_path / "m.npz"
    write_model(path, net, data, {"seed": 4, "fit": tr.evaluate_fit(net, data)})
    model = TdnnModel.load(path)
    T = net.taps
    assert model.sign_canonical and model.taps == T and model.inputs == EXTENDED
    assert model.uses_fz and model.uses_partner
    assert np.max(np.abs(model.predict_x(data.x) - tr.torch_predict(net, data.x))) < 1e-6
    card = read_card(path)
    assert card["seed"] == 4 and set(card["fit"]) == {"training", "validation", "test", "total"}
    lo, hi = card["input_ranges"]["alpha_rad"]
    alpha = data.x[:, dict(input_layout(EXTENDED, T))["alpha"]]
    assert lo >= 0.0 - 1e-12 and hi <= np.abs(alpha).max() + 1e-12  # canonical: alpha windows are >= 0
    with np.load(path, allow_pickle=False) as z:  # plain arrays only
        assert "W1" in z.files and z["W1"].shape == (net.w1.shape[0], 4 * T + 2)


def test_metrics():
    y = np.array([0.3, 0.6, 0.9, 1.2])
    m = tr.metrics(y, y + 0.01)
    assert m["R"] == pytest.approx(1.0) and m["mse"] == pytest.approx(1e-4) and m["n"] == 4


def test_feature_cache_roundtrip(tmp_path):
    rng = np.random.default_rng(3)
    feats = [_feature(f"s{i}", 80 + i, 0.5 + 0.1 * i, 0.1, rng) for i in range(3)]
    for f in feats:
        f.segment = np.zeros(f.alpha.shape[0], dtype=np.int64)
        f.sat_true = rng.uniform(0, 1, f.alpha.shape)
    path = tmp_path / "features.npz"
    ds.save_features(path, feats)
    back = ds.load_features(path)
    assert [f.name for f in back] == [f.name for f in feats]
    for a, b in zip(feats, back):
        for key in ("fy_fz", "alpha", "mu", "fz", "valid", "segment", "sat_true"):
            assert np.array_equal(getattr(a, key), getattr(b, key))


def test_one_cache_entry_serves_every_stride(tmp_path):
    """The cache holds per-cycle features, so a recipe that cuts its windows more sparsely reuses the entry."""
    rng = np.random.default_rng(4)
    calls = []

    def simulate(plans, progress):
        calls.append(len(plans))
        feats = [_feature(p["name"], 200, 0.6, 0.12, rng) for p in plans]
        for f in feats:
            f.segment = np.zeros(f.alpha.shape[0], dtype=np.int64)
            f.sat_true = rng.uniform(0, 1, f.alpha.shape)
        return feats

    dense = ds.DatasetRecipe(n_scenarios=8, taps=10, stride=2, seed=1, inputs=PAPER)
    sparse = dataclasses.replace(dense, stride=6)
    assert dense.key() == sparse.key()
    a = ds.build_dataset(dense, cache_dir=tmp_path, progress=False, simulate_fn=simulate)
    b = ds.build_dataset(sparse, cache_dir=tmp_path, progress=False, simulate_fn=simulate)
    assert calls == [8]  # simulated once
    assert 2.5 < a.y.size / b.y.size < 3.5


def test_threshold_replay_reproduces_the_estimator(tmp_path):
    """Replaying the recorded arbiter calls with the estimator's own parameters gives its published mu exactly; a
    lower disagreement threshold can only add NLS_FALLBACK cycles."""
    pytest.importorskip("sim_bridge.simulate")
    from sim_bridge.frames import samples
    from sim_bridge.scenario import scenario_from_dict
    from sim_bridge.simulate import simulate
    from trfcd.estimation.pipeline import Estimator
    from trfcd.estimation.types import Status
    from trfcd.params import load_vehicle
    from trfcd.training.export import write_model

    recipe = ds.DatasetRecipe(taps=50)
    rng = np.random.default_rng(0)
    feats = [_feature(f"s{i}", 200, float(rng.choice(ds.MU_GRID)), 0.12, rng) for i in range(12)]
    data = ds.windows_from_features(feats, recipe, ds.split_scenarios(12, recipe.fractions, 0))
    net, _ = tr.train_network(data.x, data.y, data.split, _cfg(), progress=False, sign_canonical=True)
    path = tmp_path / "m.npz"
    write_model(path, net, data, {})
    d = {
        "duration_s": 3.0,
        "speed_m_s": 9.0,
        "seed": 1,
        "steering": {"input": "road_wheel", "unit": "deg", "type": "constant", "value": -15.0},
        "mu": 0.7,
    }
    res = simulate(scenario_from_dict(d, name="replay"))
    est = Estimator(load_vehicle(), model=path)
    rec = th._Recorder(est.arbiter)
    est.arbiter = rec
    published, excursion = [], []
    for s in samples(res):
        before = len(rec.calls)
        published.append(est.step(s).mu)
        if len(rec.calls) > before and rec.calls[-1][0] == "step":
            excursion.append(est.domain_excursion.copy())
    published = np.array(published)
    mu, status, _ = th.replay(rec.calls, rec._arb)
    assert np.array_equal(mu, published)
    _, status_low, _ = th.replay(rec.calls, rec._arb, threshold=0.01)
    fb = int(Status.NLS_FALLBACK)
    assert np.sum(status_low == fb) >= np.sum(status == fb)
    # other domain margins, replayed from the recorded excursions, are what an estimator with them publishes
    run = th.ValidationRun(rec.calls, np.zeros((len(rec.calls), 4)), rec._arb, domain_excursion=np.array(excursion))
    assert np.array(excursion)[:, 2, :2].max() > 0.5  # the turn takes the front loads far out of the toy's range
    wide = {"fy_fz": 1.0, "alpha": 1.0, "fz": 1.0}
    params = dataclasses.replace(est.arbiter_params, **{f"domain_margin_{k}": v for k, v in wide.items()})
    other = Estimator(load_vehicle(), model=path, arbiter_params=params).run(samples(res))
    mu_wide, status_wide, _ = th.replay(th.at_margins(run, wide).calls, rec._arb)
    assert np.array_equal(mu_wide, other["mu"]) and np.array_equal(status_wide, other["status"])
    assert np.sum(status_wide == fb) < np.sum(status == fb)


def test_the_shipped_fusion_trusts_a_window_near_the_limit_more():
    """The shipped card's per-window noise, chosen on the recipe's validation scenarios: below the limit a window
    fits many values of mu, near it few, so its sd falls with the saturation."""
    import json

    from trfcd.training.export import default_model_path

    fusion = json.loads(default_model_path().with_suffix(".json").read_text())["fusion"]
    sd, edges = np.asarray(fusion["sd"]), np.asarray(fusion["s_edges"])
    linear = sd[: int(np.searchsorted(edges, 0.4)) + 1]  # saturation below 0.4
    limit = sd[int(np.searchsorted(edges, 0.9)) + 1 :]  # 0.9 and above
    assert limit.max() < 0.5 * linear.min()


def test_select_only_rechooses_the_run_time_tuning_and_keeps_the_weights(tmp_path, capsys):
    """`trfcd train --select-only`: validation runs of the card's recipe -> "fusion" and "arbiter" entries."""
    import argparse
    import json

    from trfcd.estimation.tdnn import TdnnModel
    from trfcd.training.export import default_model_path

    shipped = TdnnModel.load(default_model_path())
    card = json.loads(json.dumps(shipped.card))
    card["data"]["recipe"]["n_scenarios"] = 40  # 6 validation scenarios: a short run
    for key in ("fusion", "arbiter"):
        card.pop(key)
    path = tmp_path / "m.npz"
    shipped.save(path, card)
    weights = path.read_bytes()
    parser = argparse.ArgumentParser()
    tr.add_arguments(parser)
    assert tr.run(parser.parse_args(["--select-only", "--out", str(path), "--no-progress"])) == 0
    assert path.read_bytes() == weights
    new = json.loads(path.with_suffix(".json").read_text())
    fusion = new["fusion"]
    assert len(fusion["sd"]) == len(fusion["s_edges"]) + 1
    assert fusion["q_per_s"] in fsel.Q_CANDIDATES + fsel.Q_OWN
    # (that a window near the limit says more about mu is asserted on the shipped card below: 6 validation
    # scenarios are too few to show it for every net, stop 19's gave 0.115 against 0.109)
    sel = fusion["selection"]["rms_by_q"]
    assert sel[fusion["selection"]["chosen"]] <= 1.01 * min(sel.values())  # the rule: the quickest within 1 %
    assert fusion["p0"] + fusion["p0_common"] == pytest.approx(fsel.P0_TOTAL)
    assert new["arbiter"]["disagree_threshold"] > 0 and new["arbiter"]["selection"]["scenarios"] >= 3
    # each input's domain margin: the smallest within 1 % of the RMS with every check at the widest
    dom = new["arbiter"]["domain_selection"]["rms_by_margin"]
    for k, table in dom.items():
        chosen = new["arbiter"][f"domain_margin_{k}"]
        ok = [m for m in th.MARGINS if table[f"{m:g}"] <= 1.01 * table[f"{th.MARGINS[-1]:g}"]]
        assert chosen == min(ok)
    assert new["arbiter"]["mu_trained_min"] == 0.3  # the training runs' lowest road: the low-mu check
    assert "fusion (validation scenarios)" in capsys.readouterr().out


def test_a_data_sheets_c_alpha_is_checked_against_its_own_tire(tmp_path):
    from trfcd.params import load_vehicle, stiffness_mismatch, tire_cornering_stiffness_n_rad

    root = ds.REPO_ROOT
    for f in (None, *sorted((root / "benchmarks/cars").glob("*.toml"))):
        v = load_vehicle(f)
        assert stiffness_mismatch(v) == []
        kf, kr = tire_cornering_stiffness_n_rad(v)
        assert v.estimator.cornering_stiffness_front_n_rad == pytest.approx(kf, rel=1e-3)
        assert v.estimator.cornering_stiffness_rear_n_rad == pytest.approx(kr, rel=1e-3)
    bad = load_vehicle(None, {"estimator": {"cornering_stiffness_rear_n_rad": 45000.0}})
    (msg,) = stiffness_mismatch(bad)
    assert "cornering_stiffness_rear_n_rad = 45000" in msg and "35822" in msg and "+26 %" in msg


def _without(plan: dict, *keys: str) -> dict:
    """The plan less `keys`: what a recipe knob must leave as it was."""
    return {k: v for k, v in plan.items() if k not in keys}


def _knob_recipes(n: int, seed: int, knob: str, default: float, value: float, **base_kw):
    """The default recipe (with `base_kw`) and one with `knob` at `value`: the knob at its default keeps the cache
    key (the recipes before the knob keep their cache entries), another value makes a new one."""
    base = ds.DatasetRecipe(n_scenarios=n, seed=seed, **base_kw)
    assert base.key() == dataclasses.replace(base, **{knob: default}).key()
    other = dataclasses.replace(base, **{knob: value})
    assert other.key() != base.key()
    return base, other


def test_noise_scale_max_widens_only_the_noise_and_keeps_the_default_recipe():
    """--noise-scale-max M draws each run's sensor noise scale in [0.7, M]; every other part of every plan, and the
    default recipe's cache key (M = 1.5, the range before the knob), stay as they were."""
    base, wide = _knob_recipes(40, 3, "noise_scale_max", 1.5, 3.0, **ds.HELD_OUT_NOISE)
    scales = []
    for pa, pb in zip(ds.generate_plans(base), ds.generate_plans(wide)):
        assert 0.7 <= pa["noise_scale"] <= 1.5 and 0.7 <= pb["noise_scale"] <= 3.0
        scales.append(pb["noise_scale"])
        assert _without(pa, "noise_scale") == _without(pb, "noise_scale")
    assert max(scales) > 1.5  # 40 draws in [0.7, 3.0]: P(none above 1.5) = (0.8 / 2.3)^40, nil


def test_noise_scale_log_draws_log_uniform_from_the_same_stream():
    """--noise-scale-log takes the same one draw as the uniform scale, mapped log-uniform onto [0.7, max]: every
    other part of every plan is the uniform recipe's, the default cache key holds, and the draws lean low (the
    log-uniform median of [0.7, 3.0] is 1.45, the uniform's 1.85). The recipe before stop 26 (0.7-1.5, uniform)
    keeps its cache key; the shipped one (0.7-3, log-uniform) is the default."""
    assert dataclasses.replace(ds.DatasetRecipe(), **ds.HELD_OUT_NOISE).key() == "d20f0e3676bd6906"
    assert (ds.DatasetRecipe().noise_scale_max, ds.DatasetRecipe().noise_scale_log) == (3.0, True)
    uni = ds.DatasetRecipe(n_scenarios=200, seed=3, noise_scale_max=3.0, noise_scale_log=False)
    log_ = dataclasses.replace(uni, noise_scale_log=True)
    assert log_.key() != uni.key()
    a, b = ds.generate_plans(uni), ds.generate_plans(log_)
    for pa, pb in zip(a, b):
        assert 0.7 <= pb["noise_scale"] <= 3.0
        assert _without(pa, "noise_scale") == _without(pb, "noise_scale")
        u = (pa["noise_scale"] - 0.7) / 2.3  # the uniform draw behind both
        assert pb["noise_scale"] == pytest.approx(0.7 * (3.0 / 0.7) ** u, abs=2e-3)
    assert np.median([p["noise_scale"] for p in b]) < np.median([p["noise_scale"] for p in a]) - 0.2


def test_low_mu_share_puts_runs_on_ice_at_the_same_demand_and_keeps_the_rest():
    """--low-mu-share S moves S of the scenarios to roads of mu 0.1-0.3 (with patches of the usual range) and
    scales their steering to the same demand ratio on the new road; every other scenario, every other part of a
    moved one, and the default recipe's cache key, stay as they were. The card's trained range follows."""
    base, low = _knob_recipes(80, 5, "low_mu_share", 0.0, 0.5)
    assert ds.mu_trained_min(base) == 0.3 and ds.mu_trained_min(low) == 0.1
    moved, below, checked = 0, [], 0
    for pa, pb in zip(ds.generate_plans(base), ds.generate_plans(low)):
        rest = ("mu", "mu_mode", "steer_table")
        assert _without(pa, *rest) == _without(pb, *rest)
        if not pb["mu_mode"].startswith("low_"):
            assert pb == pa
            continue
        moved += 1
        mus = [m for w in pb["mu"] for _, m in w]
        assert all(0.1 <= m <= 1.2 for m in mus)
        below += [m < 0.3 for m in mus]
        front = lambda p: float(np.mean([m for w in p["mu"][:2] for _, m in w]))  # noqa: E731
        peak = lambda p: max(abs(d) for _, d in p["steer_table"])  # noqa: E731
        # a constant turn's peak is the amplitude itself: compare where neither was clipped at max_steer_rad
        if pa["kind"] == "constant" and max(peak(pa), peak(pb)) < base.max_steer_rad - 1e-9:
            checked += 1
            assert peak(pb) == pytest.approx(peak(pa) * front(pb) / front(pa), rel=1e-9)
    assert 25 <= moved <= 55 and checked >= 5  # 80 draws at 0.5, 40 % constant turns
    assert 0.5 <= np.mean(below) <= 0.9  # 70 % of a low run's roads are below 0.3, the rest of the usual range


def _ramped_plans(base: ds.DatasetRecipe, other: ds.DatasetRecipe):
    """(plan, steer table of base, of other) for the constant turns and steps of two recipes whose plans differ in
    the steer table alone (asserted), and only there: every other plan is the same (asserted)."""
    for pa, pb in zip(ds.generate_plans(base), ds.generate_plans(other)):
        assert _without(pa, "steer_table") == _without(pb, "steer_table")
        if pa["kind"] not in ("constant", "steps"):
            assert pb == pa
            continue
        yield pa, np.array(pa["steer_table"]), np.array(pb["steer_table"])


def test_steer_ramp_min_shortens_only_the_ramps_and_keeps_the_default_recipe():
    """--steer-ramp-min-s R draws the ramps into a constant turn and to a new step level in [R, ...] instead of
    [0.8, 3] and [0.2, 2] s (the same quantile of the same draw); every other part of every plan, and the default
    recipe's cache key, stay as they were."""
    base, fast = _knob_recipes(80, 6, "steer_ramp_min_s", 0.0, 0.1)
    shortest = []
    for _, ta, tb in _ramped_plans(base, fast):
        assert ta.shape == tb.shape and np.allclose(np.abs(ta[:, 1]), np.abs(tb[:, 1]))  # the same levels
        ramps_a = np.diff(ta[:, 0])[np.diff(ta[:, 1]) != 0]
        ramps_b = np.diff(tb[:, 0])[np.diff(tb[:, 1]) != 0]
        assert np.all(ramps_b <= ramps_a + 1e-12)  # each ramp as short or shorter, none moved
        if ramps_b.size:
            shortest.append(ramps_b.min())
    assert min(shortest) < 0.2  # ramps below the old shortest (0.2 s) appear


def test_steer_rate_draws_the_ramps_rate_apart_from_their_size():
    """--steer-rate-rad-s R runs the ramps into a constant turn and to a new step level at a drawn rate within
    [R / 5, 5 R] (durations kept in [0.1, 3] and [0.1, 2] s) instead of a drawn duration. A ramp's size follows the
    road's mu (each run steers to a demand ratio of its mu); with a drawn duration its rate follows the size, with
    a drawn rate far less (only where a duration bound clips it). The levels, every other part of every plan, and
    the default recipe's cache key stay as they were."""
    from scipy.stats import spearmanr

    r = 0.105
    base, rated = _knob_recipes(160, 7, "steer_rate_rad_s", 0.0, r)
    ramps: dict[str, list[tuple[float, float, bool]]] = {"base": [], "rated": []}  # (size rad, rate rad/s, free)
    for pa, ta, tb in _ramped_plans(base, rated):
        # the same levels (a slower last ramp may end at the end of the run, where the table drops the duplicate)
        assert np.array_equal(np.unique(ta[:, 1].round(12)), np.unique(tb[:, 1].round(12)))
        assert np.all(np.diff(tb[:, 0]) > 0)
        longest = 3.0 if pa["kind"] == "constant" else 2.0
        for key, tab in (("base", ta), ("rated", tb)):
            size, dt = np.abs(np.diff(tab[:, 1])), np.diff(tab[:, 0])
            ramp = (size > 1e-4) & (tab[1:, 0] < pa["duration_s"] - 1e-9)  # not cut by the end of the run
            assert np.all(dt[ramp] >= 0.1 - 1e-12)
            free = (dt > 0.1 + 1e-9) & (dt < longest - 1e-9)  # a duration not held at a bound
            ramps[key] += list(zip(size[ramp], size[ramp] / dt[ramp], free[ramp]))
    size_a, rate_a, _ = np.array(ramps["base"]).T
    size_b, rate_b, free_b = np.array(ramps["rated"]).T
    free_b = free_b.astype(bool)
    assert free_b.sum() >= 30 and np.all((rate_b[free_b] >= r / 5 - 1e-9) & (rate_b[free_b] <= 5 * r + 1e-9))
    assert spearmanr(size_a, rate_a).statistic > 0.7  # a drawn duration: the bigger ramp is the faster one
    assert spearmanr(size_b, rate_b).statistic < 0.5
