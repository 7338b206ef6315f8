"""Markdown performance table from a `trfcd bench --json` report (for the README).

.venv/bin/trfcd bench --json --plots out/bench > out/bench/bench.json
.venv/bin/python benchmarks/report_md.py out/bench/bench.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

ROWS = (
    ("tdnn_us", "TDNN, numpy (`TdnnModel.predict`)", "<= 20 us"),
    ("tdnn_torch_us", "TDNN, torch, same weights", ""),
    ("nls_us", "NLS, trfcd, per cycle (`NlsEstimator.step`: warm start, periodic global search)", "<= 200 us"),
    ("nls_scipy_us", "NLS, `scipy.optimize.least_squares`, same windows", "trfcd >= 10x faster"),
    ("step_us", "`Estimator.step` (whole chain)", "p99 <= 1 ms"),
    ("cycle_us", "daemon cycle, virtual bus (cycle-closing frame in -> TRFC_RR out)", "p99 <= 2 ms"),
)
DETAIL = {
    "tdnn_us": "tdnn",
    "tdnn_torch_us": "tdnn_torch",
    "nls_us": "nls",
    "nls_scipy_us": "nls_scipy",
    "step_us": "step",
    "cycle_us": "cycle",
}
TARGET_KEY = {"nls_scipy_us": "nls_10x_faster_than_scipy"}


def _ok(v: Any) -> str:
    return "" if v is None else ("met" if v else "**missed**")


def table(r: dict[str, Any]) -> str:
    m = r.get("machine", {})
    det = r.get("detail", {})
    tg = r.get("targets", {})
    out = [
        f"Machine: {m.get('cpu')}, {m.get('cores')} cores; load average {m.get('load_avg_start')} at the start, "
        f"{m.get('load_avg_end')} at the end (shared with other jobs); python {m.get('python')}, numpy "
        f"{m.get('numpy')}, scipy {m.get('scipy')}.",
        "",
        "| per call, 4 wheels | n | p50 us | p99 us | max us | CPU p50 / p99 us | target |",
        "|---|---:|---:|---:|---:|---:|---|",
    ]
    for key, label, target in ROWS:
        v = r.get(key)
        d = det.get(DETAIL[key]) or {}
        n = d.get("n", d.get("measured", ""))
        cpu = d.get("cpu_us")
        cpu_s = f"{cpu['p50']:.0f} / {cpu['p99']:.0f}" if isinstance(cpu, dict) else ""
        ok = _ok(tg.get(TARGET_KEY.get(key, key)))
        if v is None:
            out.append(f"| {label} | | n/a | | | | {target} |")
        else:
            out.append(
                f"| {label} | {n} | {v['p50']:.1f} | {v['p99']:.1f} | {v['max']:.1f} | {cpu_s} | {target} {ok} |"
            )
    ng = det.get("nls_global")
    if ng:
        out.append(
            f"| NLS, trfcd, global search alone (`NlsFitter.fit` from scratch) | {ng.get('n')} | {ng['p50']:.1f} | "
            f"{ng['p99']:.1f} | {ng['max']:.1f} | | |"
        )
    rat = r.get("ratios", {})
    out += [
        "",
        f"Ratios of medians, same run: NLS / TDNN {rat.get('nls_over_tdnn')}x (paper {rat.get('paper_nls_over_tdnn')}x); "
        f"scipy / trfcd NLS {rat.get('scipy_over_trfcd_nls')}x; torch / numpy TDNN {rat.get('torch_over_numpy_tdnn')}x.",
        "",
        "| throughput and load | value | target |",
        "|---|---|---|",
    ]
    rp = det.get("replay") or {}
    if r.get("replay_x_realtime") is not None:
        out.append(
            f"| replay of a {rp.get('log_s', 0):.0f} s log ({rp.get('frames')} frames) | "
            f"{r['replay_x_realtime']:.1f}x real time, {r['frames_per_s']:.0f} frames/s | >= 20x "
            f"{_ok(tg.get('replay_x_realtime'))} |"
        )
    ld = r.get("load")
    if ld:
        e = det.get("load", {})
        out.append(
            f"| saturated bus, {e.get('duration_s')} s at {ld['frames_per_s']:.0f} frames/s (half foreign IDs) | "
            f"lost cycles {ld['lost_cycles']}, queue overflows {ld['queue_overflows']}, cycle p99 "
            f"{ld['cycle_p99_us']:.0f} us | no lost cycles {_ok(tg.get('load_no_lost_cycles'))} |"
        )
    tr = det.get("training") or {}
    c = tr.get("card") or {}
    if c:
        out.append(
            f"| training (model card): `trfcd train` wall time to test R {c.get('test_R') or float('nan'):.4f} | "
            f"{c.get('wall_s') or float('nan'):.0f} s ({c.get('optimiser_s') or float('nan'):.0f} s optimiser) | "
            "paper: 7002 s, R 0.9406 |"
        )
    t = tr.get("timed_run") or {}
    if t:
        out.append(
            f"| training throughput (Adam, batch {t.get('batch')}, {t.get('threads')} threads, timed here) | "
            f"{t.get('samples_per_s') or float('nan'):.0f} samples/s | |"
        )
    bd = det.get("step_breakdown_mean_us") or {}
    if bd:
        out += [
            "",
            "`Estimator.step` mean CPU time by stage (us): "
            + ", ".join(f"{k} {v}" for k, v in bd.items() if k not in ("cycles", "nls_fit_share", "step"))
            + f"; total {bd.get('step')} (NLS fit in {100 * bd.get('nls_fit_share', 0):.0f} % of cycles).",
        ]
    dbd = det.get("daemon_breakdown_mean_us") or {}
    if dbd:
        out.append(
            "Daemon work per cycle, mean CPU us: "
            + ", ".join(f"{k} {v}" for k, v in dbd.items() if k != "cycles")
            + " (assemble includes decode; send is python-can's virtual bus)."
        )
    return "\n".join(out)


def main() -> int:
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    sys.stdout.write(table(json.loads(Path(sys.argv[1]).read_text())) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
