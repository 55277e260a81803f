"""Monte Carlo consistency of the smoothed attitude: NEES vs its chi-square band, 3-sigma
containment, RMS errors (issue 5 "honest uncertainty" target), over >= 20 seeds.

Run: ``.venv/bin/python benchmarks/bench_montecarlo.py [--seeds 20] [--quick] [--workers 1]
[--scenarios freja,orsted] [--freja-duration-s 600] [--freja-rate-hz 8] [--orsted-duration-s 23800]
[--per-seed] [--json FILE] [--first-seed 1] [--start ISO] [--estimator KEY=VALUE ...] [--detector KEY=VALUE ...]
[--calibration KEY=VALUE ...] [--boom-tau-s S] [--transverse-inertia-error F] [--libration-deg A]``.
``--start`` starts every pass at that UTC epoch instead of the scenario's (another season: Sun,
eclipse and field geometry change; e.g. ``--start 2025-06-21T12:00:00Z``).
``--estimator`` / ``--detector`` / ``--calibration`` append those keys to every simulated mission file (ablations, e.g.
``--estimator auroral_consider_nT=50``).
``--boom-tau-s`` replaces the simulated boom's thermal lag (``ThermalSpec.boom_tau_s``, two cascaded
first-order lags, 90 s in the scenarios): a robustness probe of the inertia walk after eclipse
transitions (docs/validation.md, twenty-fifth session).
``--transverse-inertia-error F`` writes the mission file's two transverse principal moments as the
simulator's true ones times ``1 - F`` and ``1 + F`` (the spin or boom axis keeps the mission file's
value): a mission file far off, as a CAD estimate can be (docs/validation.md, thirtieth session).
``--libration-deg A`` replaces a pointer's simulated libration amplitude (``Scenario.libration_deg``,
3 deg for orsted): a probe of the start from no prior attitude (docs/validation.md, thirty-second
session).
``--quick`` = 5 seeds, freja 300 s, orsted 2 orbits (a smoke run, not the target).

Per seed ``s`` (``--first-seed`` .. +M-1): ``recon.sim.simulate(scenario, seed=s)`` -> ``recon.pipeline.run_pass``
(the whole pipeline, unknown initial attitude, self-calibrated) -> score the smoothed attitude
against the truth. The final :class:`recon.mekf.Estimate` is captured (by wrapping the
estimator entry point the pipeline calls) for its full smoothed 3x3 attitude covariance.

NEES (3 dof) at each sample ``k``: ``e_k^T P_k^-1 e_k`` with ``e_k`` the rotation vector of
``q_true^-1 (x) q_est`` (body axes, rad) and ``P_k`` the smoothed attitude block of the error
covariance (``NEES_full``); ``NEES_diag`` uses only the product's ``sigma_{x,y,z}_deg``.
If the filter is consistent, ``NEES_k ~ chi2(3)``, so E = 3. The band of a MEAN of NEES values
depends on how many of them are independent, and successive samples of one pass are strongly
correlated (the error is a slow process, seconds to an orbit). Two honest ways, both printed:

A. Per epoch, across seeds (Bar-Shalom, Li & Kirubarajan 2001, sec. 5.4.2): the M runs are
   independent, so ``M * mean_s NEES_k ~ chi2(3M)``; band ``[chi2.ppf(.025, 3M), chi2.ppf(.975,
   3M)] / M``. A consistent filter has ~95 % of the epochs inside; the fraction above (over-
   confident) and below (pessimistic) are printed.
B. Over the whole run: the grand mean over seeds and samples, with the correlation accounted for
   by an effective sample count. From each seed's NEES series (its mean removed) the
   autocorrelation ``rho(j)`` is estimated and averaged over seeds; the integrated
   autocorrelation time ``tau = 1 + 2 sum_j rho(j)`` is summed with Sokal's automatic window
   (stop at the first ``j >= 5 tau(j)``; Sokal 1997, "Monte Carlo methods in statistical
   mechanics", sec. 3). ``N_eff = N / tau`` per seed; the grand mean times ``M N_eff`` is taken
   as ``chi2(3 M N_eff)`` (mean 3 and variance ``6 tau / (M N)``, what a correlated chi2(3)
   stream gives); band ``chi2.ppf([.025, .975], 3 M N_eff) / (M N_eff)``. ``tau`` is estimated
   from the data, including any convergence transient, so it is an approximation; A is exact
   for independent runs.

Targets (issue 5): within 3 sigma on every axis for >= 95 % of samples; NEES inside its 95 %
chi-square band. Prints one table per scenario; exit status 0 (this is a measurement).
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
import tomllib
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np


def _perturb_transverse_moments(d: Path, frac: float) -> None:
    """Rewrite ``d/mission.toml``'s principal moments: the two transverse axes (all but the largest
    for a spinner, the smallest for a pointer's boom: the axis whose moment the filter estimates is
    left as the file has it) become ``truth.json``'s sunlit moments times ``1 - frac``, ``1 + frac``
    in axis order."""
    import json
    import re

    from recon.config import load_mission

    m = d / "mission.toml"
    mission = load_mission(m)
    inr = np.asarray(mission.inertia, float).copy()
    true = np.asarray(json.loads((d / "truth.json").read_text())["principal_inertia_sunlit_kgm2"], float)
    keep = int(np.argmax(inr)) if mission.kind == "spinner" else int(np.argmin(inr))
    tr = [i for i in range(3) if i != keep]
    inr[tr] = true[tr] * np.array([1.0 - frac, 1.0 + frac])
    text, n = re.subn(r"principal_inertia_kgm2 = \[[^\]]*\]",
                      "principal_inertia_kgm2 = [%s]" % ", ".join(repr(float(v)) for v in inr), m.read_text())
    if n != 1:
        raise ValueError(f"{m}: expected one principal_inertia_kgm2 key, found {n}")
    m.write_text(text)


def _one(scenario: str, seed: int, duration_s: float | None, rate_hz: float | None, root: str,
         estimator: tuple = (), start: str | None = None, boom_tau_s: float | None = None,
         transverse_error: float | None = None, libration_deg: float | None = None) -> dict:
    """Simulate, run, score one seed (in a worker process).  ``estimator``: TOML lines (``"[section]"``
    headers and ``"key = value"``) appended to the mission file (ablations); ``boom_tau_s`` the
    simulated boom's thermal lag instead of the scenario's; ``transverse_error`` the mission file's
    transverse moments set to the true ones times ``1 -/+ transverse_error``; ``libration_deg`` the
    simulated libration amplitude instead of the scenario's."""
    import dataclasses
    import logging

    import pyarrow.parquet as pq

    import recon.pipeline as pipeline
    from recon.config import load_mission
    from recon.sim import simulate, write_simulation
    from recon.validation import attitude_error_body_deg, axis_error_deg, detection_rates

    logging.getLogger("recon").setLevel(logging.ERROR)
    d = Path(root) / f"{scenario}-{seed}"

    class Refinement(logging.Handler):  # what run_pass decided about the calibration refinement
        verdict = "none"
        rms_nT = None  # (scalar, refined) residual RMS it compared

        def emit(self, record):
            msg = record.getMessage()
            for what, tag in (("refined calibration", ""), ("second iteration", "iteration ")):
                for v in ("adopted", "rejected"):
                    if msg.startswith(what) and f" {v}: residual RMS" in msg:
                        Refinement.verdict = tag + v
                        if isinstance(record.args, tuple) and len(record.args) >= 2:
                            a, b = float(record.args[0]), float(record.args[1])
                            Refinement.rms_nT = (a, b) if v == "adopted" else (b, a)

    pipe_log = logging.getLogger("recon.pipeline")
    tally = Refinement(level=logging.INFO)
    pipe_log.addHandler(tally)
    pipe_log.setLevel(logging.INFO)
    t0 = time.perf_counter()
    scen = scenario
    if boom_tau_s is not None or libration_deg is not None:
        from recon.sim.scenarios import SCENARIOS

        scen = SCENARIOS[scenario]
        if boom_tau_s is not None:
            scen = dataclasses.replace(scen, thermal=dataclasses.replace(scen.thermal, boom_tau_s=float(boom_tau_s)))
        if libration_deg is not None:
            scen = dataclasses.replace(scen, libration_deg=float(libration_deg))
    write_simulation(simulate(scen, seed=seed, start=start, duration_s=duration_s, rate_hz=rate_hz), d)
    if transverse_error is not None:
        _perturb_transverse_moments(d, float(transverse_error))
    if estimator:
        m = d / "mission.toml"
        m.write_text(m.read_text() + "\n" + "\n".join(estimator) + "\n")
    captured = []
    real = pipeline.estimate_stage

    def spy(*a, **k):
        est = real(*a, **k)
        captured.append(est)
        return est

    pipeline.estimate_stage = spy
    t1 = time.perf_counter()
    try:
        res = pipeline.run_pass(d / "telemetry.parquet", d / "tle.txt", d / "mission.toml", d / "out")
    except Exception as e:  # noqa: BLE001 - a failed seed is a result to count, not a crash
        return {"scenario": scenario, "seed": seed, "error": f"{type(e).__name__}: {str(e).splitlines()[0][:200]}"}
    finally:
        pipeline.estimate_stage = real
        pipe_log.removeHandler(tally)
    t2 = time.perf_counter()
    a = pq.read_table(res.attitude_path).to_pydict()
    tr = pq.read_table(d / "truth.parquet")
    q_est = np.stack([np.asarray(a[c], float) for c in ("qx", "qy", "qz", "qw")], 1)
    q_true = np.stack([tr.column(c).to_numpy() for c in ("qx", "qy", "qz", "qw")], 1)
    sig = np.stack([np.asarray(a[f"sigma_{c}_deg"], float) for c in "xyz"], 1)
    err_deg = attitude_error_body_deg(q_est, q_true)
    e = np.radians(err_deg)
    # the estimate run_pass kept (the refinement's re-estimate may have been rejected), with the
    # covariance terms it reported (a deterministic recomputation)
    kept = [c for c in captured if np.allclose(np.abs(np.sum(c.q_gcrs_from_body * q_est, axis=1)), 1.0, atol=1e-9)]
    est = (kept[-1] if kept else captured[-1]).with_covariance_terms()
    # the reported attitude covariance (smoothed block + hypothesis-mixture and consider terms)
    P = np.asarray(est.attitude_cov_rad2 if est.attitude_cov_rad2 is not None else est.smoothed.P[:, :3, :3])
    integrity = res.summary.get("integrity")
    if integrity is not None and not integrity["consistent"]:  # the product: attitude not determined
        P = np.broadcast_to(np.eye(3) * np.pi ** 2, P.shape)
    # a covariance block that is not finite and positive definite gives no NEES (counted); positive
    # relative to its largest eigenvalue (an eigenvalue of 1e-300 still made solve() raise: freja
    # 1800 s with --detector deweight_factor=400)
    pd = np.all(np.isfinite(P.reshape(len(P), -1)), axis=1)
    ev = np.linalg.eigvalsh(P[pd])
    pd[pd] = ev.min(axis=1) > 1e-12 * np.maximum(ev.max(axis=1), 1e-300)
    nees_full = np.full(len(P), np.nan)
    nees_full[pd] = np.einsum("ni,ni->n", e[pd], np.linalg.solve(P[pd], e[pd][:, :, None])[:, :, 0])
    nees_diag = np.sum((err_deg / sig) ** 2, axis=1)
    det = detection_rates(np.asarray(a["disturbed"], bool), tr.column("fac_nT").to_numpy())
    spin = int(np.argmax(load_mission(d / "mission.toml").inertia))  # spinner: max axis; orsted: boom is min
    return {
        "scenario": scenario, "seed": seed, "n": len(q_est), "sim_s": t1 - t0, "run_s": t2 - t1,
        "err_deg": err_deg.astype(np.float32), "sigma_deg": sig.astype(np.float32),
        "nees_full": nees_full, "nees_diag": nees_diag, "bad_cov": int((~pd).sum()),
        "spin_axis_deg": axis_error_deg(q_est, q_true, spin),
        "converged_after_s": res.summary.get("converged_after_s"), "detected": det["detected"],
        "false_alarm": det["false_alarm"], "refinement": Refinement.verdict, "refinement_rms_nT": Refinement.rms_nT,
        "integrity": integrity,
    }


def integrated_autocorr_time(series: list[np.ndarray], c: float = 5.0) -> float:
    """Integrated autocorrelation time (samples) of stationary-ish series, ACF averaged over the
    series (each mean-removed), summed with Sokal's window: the first ``j >= c * tau(j)``."""
    n = min(len(s) for s in series)
    acf = np.zeros(n)
    for s in series:
        x = np.asarray(s[:n], float) - np.mean(s[:n])
        f = np.fft.rfft(x, 2 * n)
        r = np.fft.irfft(f * np.conj(f))[:n]
        acf += r / r[0] if r[0] > 0 else 0.0
    acf /= len(series)
    tau = 1.0
    for j in range(1, n):
        tau += 2.0 * acf[j]
        if j >= c * tau:
            break
    return max(tau, 1.0)


def consistency(rows: list[dict], key: str = "nees_full") -> dict:
    """Tests A and B of the module docstring on the successful seeds."""
    from scipy.stats import chi2

    M = len(rows)
    n = min(r["n"] for r in rows)
    X = np.stack([np.asarray(r[key][:n], float) for r in rows])  # (M, n)
    finite = np.all(np.isfinite(X), axis=0)
    X = X[:, finite]
    n = X.shape[1]
    lo_a, hi_a = chi2.ppf([0.025, 0.975], 3 * M) / M
    ens = X.mean(axis=0)
    tau = integrated_autocorr_time(list(X))
    n_eff = n / tau
    dof = 3 * M * n_eff
    lo_b, hi_b = chi2.ppf([0.025, 0.975], dof) / (M * n_eff)
    grand = float(X.mean())
    return {
        "M": M, "n": n, "A_band": (lo_a, hi_a), "A_inside": float(np.mean((ens >= lo_a) & (ens <= hi_a))),
        "A_above": float(np.mean(ens > hi_a)), "A_below": float(np.mean(ens < lo_a)),
        "grand_mean": grand, "median": float(np.median(X)), "tau": tau, "n_eff": n_eff, "B_band": (lo_b, hi_b),
        "B_inside": bool(lo_b <= grand <= hi_b),
    }


def per_seed(r: dict) -> dict:
    """One seed's summary numbers (what ``--per-seed`` prints and ``--json`` writes)."""
    e = r["err_deg"].astype(float)
    ok = np.all(np.isfinite(e), axis=1)
    nf = r["nees_full"][np.isfinite(r["nees_full"])]
    return {
        "seed": r["seed"], "total_rms_deg": float(np.sqrt(np.mean(np.sum(e[ok] ** 2, 1)))) if ok.any() else None,
        "axis_rms_deg": np.sqrt(np.mean(e[ok] ** 2, 0)).tolist() if ok.any() else None,
        "spin_axis_rms_deg": float(np.sqrt(np.nanmean(r["spin_axis_deg"] ** 2))),
        "within_3sigma": float(np.mean(np.all(np.abs(e) <= 3 * r["sigma_deg"], 1))),
        "nees_full_mean": float(nf.mean()) if nf.size else None, "bad_cov_samples": r["bad_cov"],
        "detected": r["detected"], "false_alarm": r["false_alarm"], "converged_after_s": r["converged_after_s"],
        "run_s": r["run_s"], "refinement": r["refinement"], "refinement_rms_nT": r["refinement_rms_nT"],
        "integrity": r.get("integrity"),
    }


def _fmt(v, f):
    """``format(v, f)``, or a right-aligned '-' of the same width for a missing number."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-".rjust(int(f.split(".")[0]))
    return format(v, f)


def report(scenario: str, rows: list[dict], failed: list[dict], show_seeds: bool = False) -> None:
    print(f"\n=== {scenario}: {len(rows)} seeds run, {len(failed)} failed ===")
    if show_seeds:
        print(f"  {'seed':>4} {'total':>8} {'x':>7} {'y':>7} {'z':>7} {'spin':>7} {'in3sig':>6} {'NEES':>9} "
              f"{'detect':>6} {'false':>6} {'conv_s':>7} {'run_s':>6}")
        for r in rows:
            d = per_seed(r)
            ax = d["axis_rms_deg"] or [None] * 3
            print(f"  {d['seed']:>4} {_fmt(d['total_rms_deg'], '8.3f')} {_fmt(ax[0], '7.3f')} {_fmt(ax[1], '7.3f')} "
                  f"{_fmt(ax[2], '7.3f')} {_fmt(d['spin_axis_rms_deg'], '7.3f')} {_fmt(d['within_3sigma'], '6.3f')} "
                  f"{_fmt(d['nees_full_mean'], '9.3g')} {_fmt(d['detected'], '6.3f')} {_fmt(d['false_alarm'], '6.3f')} "
                  f"{_fmt(d['converged_after_s'], '7.0f')} {d['run_s']:>6.1f}")
    for f in failed:
        print(f"  seed {f['seed']}: FAILED {f['error']}")
    for r in rows:
        ig = r.get("integrity")
        if ig is not None and not ig["consistent"]:
            print(f"  seed {r['seed']}: integrity test failed (calm residual {ig['ratio']:.1f} x the modelled error, "
                  f"{100 * ig['calm_unused_fraction']:.0f} % of those samples not used): attitude reported not determined")
    nan_rows = [r for r in rows if not np.all(np.isfinite(r["err_deg"]))]
    for r in nan_rows:
        print(f"  seed {r['seed']}: attitude product not finite at {int((~np.isfinite(r['err_deg'])).any(1).sum())} "
              f"of {r['n']} samples (left out of every statistic below)")
    rows = [r for r in rows if all(r is not o for o in nan_rows)]
    if not rows:
        return
    err = np.concatenate([r["err_deg"] for r in rows]).astype(float)
    sig = np.concatenate([r["sigma_deg"] for r in rows]).astype(float)
    tot = np.linalg.norm(err, axis=1)
    per_seed_tot = np.array([math.sqrt(np.mean(np.sum(r["err_deg"].astype(float) ** 2, 1))) for r in rows])
    per_seed_axis = np.array([np.sqrt(np.mean(r["err_deg"].astype(float) ** 2, 0)) for r in rows])
    per_seed_spin = np.array([math.sqrt(np.mean(r["spin_axis_deg"] ** 2)) for r in rows])
    within = np.all(np.abs(err) <= 3 * sig, axis=1)
    per_seed_within = np.array([np.mean(np.all(np.abs(r["err_deg"]) <= 3 * r["sigma_deg"], 1)) for r in rows])
    print(f"  samples per seed {rows[0]['n']}, sim {np.mean([r['sim_s'] for r in rows]):.1f} s, "
          f"run {np.mean([r['run_s'] for r in rows]):.1f} s per seed (mean)")
    print(f"  {'metric':<44} {'pooled':>9} {'median':>9} {'worst':>9}")
    print(f"  {'total 3-axis error RMS (deg)':<44} {math.sqrt(np.mean(tot ** 2)):>9.3f} "
          f"{np.median(per_seed_tot):>9.3f} {per_seed_tot.max():>9.3f}")
    for i, ax in enumerate("xyz"):
        print(f"  {'error RMS about body ' + ax + ' (deg)':<44} {math.sqrt(np.mean(err[:, i] ** 2)):>9.3f} "
              f"{np.median(per_seed_axis[:, i]):>9.3f} {per_seed_axis[:, i].max():>9.3f}")
    print(f"  {'spin/boom (max-/min-inertia) axis RMS (deg)':<44} "
          f"{math.sqrt(np.mean(np.concatenate([r['spin_axis_deg'] for r in rows]) ** 2)):>9.3f} "
          f"{np.median(per_seed_spin):>9.3f} {per_seed_spin.max():>9.3f}")
    print(f"  {'within 3 sigma on every axis (fraction)':<44} {within.mean():>9.3f} "
          f"{np.median(per_seed_within):>9.3f} {per_seed_within.min():>9.3f}   target >= 0.95")
    worst = np.argsort(per_seed_tot)[::-1][:3]
    print("  worst seeds (total RMS): " + ", ".join(f"{rows[i]['seed']} ({per_seed_tot[i]:.2f} deg)" for i in worst)
          + f"; best: {rows[int(np.argmin(per_seed_tot))]['seed']} ({per_seed_tot.min():.3f} deg)")
    det = np.array([r["detected"] for r in rows], float)
    fa = np.array([r["false_alarm"] for r in rows], float)
    if np.isfinite(det).any():
        print(f"  {'detected (>50 nT FAC), mean over seeds':<44} {np.nanmean(det):>9.3f} {np.nanmedian(det):>9.3f} "
              f"{np.nanmin(det):>9.3f}   target >= 0.90")
    print(f"  {'false alarms (quiet samples), mean':<44} {np.nanmean(fa):>9.3f} {np.nanmedian(fa):>9.3f} "
          f"{np.nanmax(fa):>9.3f}   target <= 0.02")
    verdicts = [r["refinement"] for r in rows]
    print(f"  calibration refinement: adopted on {verdicts.count('adopted')}, rejected on {verdicts.count('rejected')}, "
          f"not re-estimated on {verdicts.count('none')} of {len(rows)} seeds"
          + (f"; second iteration (same calibration) adopted on {verdicts.count('iteration adopted')}, rejected on "
             f"{verdicts.count('iteration rejected')}" if any(v.startswith("iteration") for v in verdicts) else ""))
    conv = [r["converged_after_s"] for r in rows]
    print(f"  forward filter converged (sigma < 2 deg, pipeline's own test): {sum(c is not None for c in conv)}"
          f"/{len(rows)}; median {np.median([c for c in conv if c is not None]) if any(c is not None for c in conv) else float('nan'):.0f} s")
    for key, label in (("nees_full", "NEES (full 3x3 smoothed covariance)"), ("nees_diag", "NEES (product sigmas)")):
        ok = [r for r in rows if np.all(np.isfinite(r[key]))]
        bad = [f"{r['seed']} ({int((~np.isfinite(r[key])).sum())} samples)" for r in rows if all(r is not o for o in ok)]
        if bad:
            print(f"  {label}: seeds left out (covariance not finite / not positive definite): {', '.join(bad)}")
        if not ok:
            continue
        c = consistency(ok, key)
        print(f"  {label}: grand mean {c['grand_mean']:.3g} (expect 3), median {c['median']:.3g}")
        print(f"    A per epoch, chi2(3M={3 * c['M']})/M band [{c['A_band'][0]:.2f}, {c['A_band'][1]:.2f}]: "
              f"{100 * c['A_inside']:.1f} % of epochs inside (expect ~95 %), {100 * c['A_above']:.1f} % above, "
              f"{100 * c['A_below']:.1f} % below")
        print(f"    B run mean, tau_int {c['tau']:.0f} samples -> N_eff {c['n_eff']:.1f} per seed, band "
              f"[{c['B_band'][0]:.2f}, {c['B_band'][1]:.2f}]: {'INSIDE' if c['B_inside'] else 'OUTSIDE'}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Monte Carlo NEES / 3-sigma / RMS of recon run")
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=1, help="seeds first-seed .. first-seed + seeds - 1")
    ap.add_argument("--quick", action="store_true", help="5 seeds, shorter passes (smoke run)")
    ap.add_argument("--workers", type=int, default=1, help="processes (the machine has 2 shared cores)")
    ap.add_argument("--scenarios", default="freja,orsted")
    ap.add_argument("--freja-duration-s", type=float, default=600.0)
    ap.add_argument("--freja-rate-hz", type=float, default=8.0)
    ap.add_argument("--orsted-duration-s", type=float, default=23800.0)
    ap.add_argument("--start", default=None, help="UTC start of every pass, ISO 8601 (default: the scenario's)")
    ap.add_argument("--per-seed", action="store_true", help="also print one line per seed")
    ap.add_argument("--boom-tau-s", type=float, default=None,
                    help="the simulated boom's thermal lag, s (default: the scenario's, 90 s)")
    ap.add_argument("--transverse-inertia-error", type=float, default=None, metavar="F",
                    help="the mission file's transverse moments: the true ones times 1-F and 1+F")
    ap.add_argument("--libration-deg", type=float, default=None, metavar="A",
                    help="a pointer's simulated libration amplitude, deg (default: the scenario's, 3 deg)")
    ap.add_argument("--json", type=Path, default=None, help="write the per-seed numbers to this JSON file")
    for sec, eg in (("estimator", "auroral_consider_nT=50"), ("detector", "deweight_factor=16"),
                    ("calibration", "refine_reject_ratio=1")):
        ap.add_argument(f"--{sec}", action="append", default=[], metavar="KEY=VALUE",
                        help=f"a [{sec}] key for every seed's mission file (TOML value; repeatable), e.g. {eg}")
    args = ap.parse_args(argv)
    est_lines: tuple = ()
    for sec in ("estimator", "detector", "calibration"):
        kvs = getattr(args, sec)
        if any("=" not in kv for kv in kvs):
            ap.error(f"--{sec} takes KEY=VALUE")
        for kv in kvs:
            # fail here, once, rather than as a TOML error in every seed's mission file
            k, v = (x.strip() for x in kv.split("=", 1))
            try:
                tomllib.loads(f"{k} = {v}")
            except tomllib.TOMLDecodeError:
                ap.error(f"--{sec} {kv}: {v!r} is not a TOML value; quote a string, e.g. --{sec} '{k}=\"{v}\"'")
        if kvs:
            lines = tuple(f"{kv.split('=', 1)[0].strip()} = {kv.split('=', 1)[1].strip()}" for kv in kvs)
            print(f"[{sec}] overrides: " + "; ".join(lines))
            est_lines += (f"[{sec}]",) + lines
    dump: dict = {"argv": sys.argv[1:], "seeds": {}}
    seeds = args.seeds
    fd, od = args.freja_duration_s, args.orsted_duration_s
    if args.quick:
        seeds, fd, od = min(seeds, 5), min(fd, 300.0), min(od, 11900.0)
    setup = {"freja": (fd, args.freja_rate_hz), "orsted": (od, None)}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench_mc_") as root:
        for scen in args.scenarios.split(","):
            dur, rate = setup.get(scen, (None, None))
            print(f"{scen}: {seeds} seeds, duration {dur or 'default'} s, rate {rate or 'default'} Hz"
                  + (f", starting {args.start}" if args.start else "")
                  + (f", boom thermal lag {args.boom_tau_s:g} s" if args.boom_tau_s is not None else "")
                  + (f", mission transverse moments x (1 -/+ {args.transverse_inertia_error:g})"
                     if args.transverse_inertia_error is not None else "")
                  + (f", libration {args.libration_deg:g} deg" if args.libration_deg is not None else ""), flush=True)
            jobs = [(scen, s, dur, rate, root, est_lines, args.start, args.boom_tau_s, args.transverse_inertia_error,
                     args.libration_deg)
                    for s in range(args.first_seed, args.first_seed + seeds)]
            if args.workers > 1:
                with ProcessPoolExecutor(args.workers) as ex:
                    out = list(ex.map(_one, *zip(*jobs)))
            else:
                out = [_one(*j) for j in jobs]
            good = [r for r in out if "error" not in r]
            report(scen, good, [r for r in out if "error" in r], show_seeds=args.per_seed)
            dump["seeds"][scen] = [per_seed(r) for r in good] + [r for r in out if "error" in r]
    print(f"\ntotal {time.perf_counter() - t0:.0f} s")
    if args.json is not None:
        import json

        def clean(o):  # NaN (e.g. a detection rate with no disturbed sample) -> null
            if isinstance(o, dict):
                return {k: clean(v) for k, v in o.items()}
            if isinstance(o, list):
                return [clean(v) for v in o]
            if isinstance(o, (float, np.floating)):
                return float(o) if math.isfinite(o) else None
            return o

        args.json.write_text(json.dumps(clean(dump), indent=1, allow_nan=False))
        print(f"per-seed numbers in {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
