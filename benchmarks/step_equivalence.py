"""Before/after check for speed work on the estimator: the per-cycle outputs must not change.

    .venv/bin/python benchmarks/step_equivalence.py save REF.npz [--model M.npz] [--scenarios a b ...]
    .venv/bin/python benchmarks/step_equivalence.py check REF.npz [--model M.npz]

`save` runs the current code over simulated scenarios (sim_bridge.simulate + sim_bridge.frames.samples, with a few
injected faults: held inputs, a non-finite sample, a gap in bus time) and stores every output; `check` runs the
same inputs again and compares. Pass/fail rules (the training engineer trains the TDNN on these inputs):

- TDNN inputs and forces (Estimator.features: fy_fz, alpha, fy, fz, fx_raw, fy_raw, fz_raw, pushed, segment; and
  Estimator.step: fx, fy, fz, alpha, fy_fz, mu_tdnn): |after - before| <= 1e-12 * max(1, |before|);
- NLS mu: |after - before| <= 1e-4 where the fit is identifiable (mu_std < 0.05 before and after and a fresh fit
  in both), and the NLS-fitted flags equal;
- the published mu / status / confidence are reported (they follow mu_nls through the arbiter), not gated.

Use a fixed copy of the TDNN weights for both runs (--model), since trfcd/models/ may be retrained meanwhile.
The reference of the speed work was saved from commit d20c207 (before it); to save one from any commit:

    git archive d20c207 trfcd configs dbc | tar -x -C /tmp/base && cp -r trfcd/models /tmp/base/trfcd/
    PYTHONPATH=/tmp/base .venv/bin/python benchmarks/step_equivalence.py save /tmp/ref.npz --model M.npz
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

SCENARIOS = ("constant_steer_case1", "sine_steer", "slalom", "double_lane_change", "ramp_steer", "constant_steer_case2")
FEATURE_KEYS = ("fy_fz", "alpha", "fy", "fz", "fx_raw", "fy_raw", "fz_raw", "pushed", "segment")
STEP_EXACT = ("fx", "fy", "fz", "alpha", "fy_fz", "mu_tdnn")
STEP_REPORT = ("mu", "status", "confidence", "nls_residual")
MU_STD_IDENTIFIABLE = 0.05


def _say(text: str) -> None:
    sys.stdout.write(text + "\n")


def _inject(samples: list) -> list:
    """Faults the chain must handle the same way: held inputs, a NaN sample, a 0.8 s gap in bus time."""
    from trfcd.estimation.types import Input

    out = list(samples)
    n = len(out)
    if n > 1200:
        for k in range(600, 610):
            out[k] = dataclasses.replace(out[k], stale=int(Input.GNSS_VELOCITY))
        for k in range(700, 720):
            out[k] = dataclasses.replace(out[k], stale=int(Input.TORQUE))
        bad = out[800].accel.copy()
        bad[1] = np.nan
        out[800] = dataclasses.replace(out[800], accel=bad)
        del out[1000:1080]  # 0.8 s gap: the chain restarts
    return out


def compute(scenarios: tuple[str, ...], model: str | None) -> dict[str, np.ndarray]:
    """Every compared output, keyed SCENARIO/KEY."""
    from sim_bridge.frames import samples as to_samples
    from sim_bridge.scenario import load_scenario
    from sim_bridge.simulate import simulate
    from trfcd.estimation.pipeline import Estimator
    from trfcd.params import load_vehicle

    vehicle = load_vehicle()
    res: dict[str, np.ndarray] = {}
    for name in scenarios:
        samples = _inject(to_samples(simulate(load_scenario(name))))
        est = Estimator(vehicle, model=model if model else None)
        feats = est.features(samples)
        for k in FEATURE_KEYS:
            res[f"{name}/feat_{k}"] = np.asarray(feats[k])
        est = Estimator(vehicle, model=model if model else None)
        rows: dict[str, list] = {k: [] for k in STEP_EXACT + STEP_REPORT + ("mu_nls", "mu_std", "fitted")}
        for s in samples:
            e = est.step(s)
            for k in STEP_EXACT + STEP_REPORT + ("mu_nls",):
                rows[k].append(np.array(getattr(e, k), dtype=float))
            rows["mu_std"].append(est.nls.mu_std.copy())
            rows["fitted"].append(np.array(est.nls.fitted, dtype=float))
        for k, v in rows.items():
            res[f"{name}/step_{k}"] = np.array(v)
    return res


def check(ref: dict[str, np.ndarray], new: dict[str, np.ndarray], scenarios: tuple[str, ...]) -> bool:
    ok = True
    for name in scenarios:
        worst = 0.0
        for k in [f"feat_{x}" for x in FEATURE_KEYS] + [f"step_{x}" for x in STEP_EXACT]:
            a, b = ref[f"{name}/{k}"].astype(float), new[f"{name}/{k}"].astype(float)
            if a.shape != b.shape or not np.array_equal(np.isnan(a), np.isnan(b)):
                _say(f"FAIL {name} {k}: shape or nan pattern differs")
                ok = False
                continue
            m = np.isfinite(a)
            d = np.abs(a[m] - b[m]) / np.maximum(1.0, np.abs(a[m])) if m.any() else np.zeros(1)
            worst = max(worst, float(d.max(initial=0.0)))
            if d.max(initial=0.0) > 1e-12:
                _say(f"FAIL {name} {k}: max scaled diff {d.max():.3e}")
                ok = False
        fa, fb = ref[f"{name}/step_fitted"], new[f"{name}/step_fitted"]
        ma, mb = ref[f"{name}/step_mu_nls"], new[f"{name}/step_mu_nls"]
        sa, sb = ref[f"{name}/step_mu_std"], new[f"{name}/step_mu_std"]
        ident = (fa > 0) & (fb > 0) & (sa < MU_STD_IDENTIFIABLE) & (sb < MU_STD_IDENTIFIABLE)
        dmu = np.abs(ma - mb)
        d_id = float(dmu[ident].max(initial=0.0))
        d_all = float(np.nanmax(dmu, initial=0.0))
        flags_same = bool(np.array_equal(fa, fb))
        if d_id > 1e-4 or not flags_same:
            _say(f"FAIL {name} mu_nls: max |d| identifiable {d_id:.2e} (limit 1e-4), fitted flags equal {flags_same}")
            ok = False
        rep = []
        for k in STEP_REPORT:
            a, b = ref[f"{name}/step_{k}"], new[f"{name}/step_{k}"]
            m = np.isfinite(a) & np.isfinite(b)
            rep.append(f"{k} {float(np.abs(a[m] - b[m]).max(initial=0.0)):.1e}")
        _say(
            f"{name:24s} exact-path max scaled diff {worst:.1e}; mu_nls max |d| {d_id:.1e} identifiable "
            f"({int(ident.sum())} wheel-cycles), {d_all:.1e} all; " + ", ".join(rep)
        )
    return ok


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mode", choices=("save", "check"))
    ap.add_argument("ref", type=Path)
    ap.add_argument("--model", default=None, help="TDNN weights (a fixed copy); default the shipped model")
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS))
    args = ap.parse_args(argv)
    scen = tuple(args.scenarios)
    new = compute(scen, args.model)
    if args.mode == "save":
        np.savez(args.ref, **new)
        _say(f"saved {len(new)} arrays to {args.ref}")
        return 0
    with np.load(args.ref, allow_pickle=False) as z:
        ref = {k: z[k] for k in z.files}
    ok = check(ref, new, scen)
    _say("PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
