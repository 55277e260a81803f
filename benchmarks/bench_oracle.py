"""What limits the attitude: the same seeds with parts of the simulated error removed (oracle runs).

Run: ``.venv/bin/python benchmarks/bench_oracle.py [--scenario freja] [--seeds 1,3,9,13,16]
[--duration-s 600] [--rate-hz 8] [--variants nominal,no_ring,true_reference,no_currents,clean]
[--workers 2] [--estimator KEY=VALUE ...] [--detector KEY=VALUE ...] [--json FILE]``.

Each variant simulates the seed with fields of its :class:`recon.sim.scenarios.Scenario`
replaced; the random streams are per component, so everything else in the pass is the same draw:

* ``nominal``: the scenario as shipped;
* ``no_ring``: no ring-current mean (its few-nT sinusoid stays);
* ``true_reference``: no reference-field model error (no perturbed internal field, crust,
  coloured error or ring-current mean): IGRF at the true position is the truth, except the
  ring current's sinusoid (2-8 nT) and the element set's position error;
* ``no_tle_error``: the user's element set is the truth's;
* ``no_currents``: no field-aligned currents (``fac_amplitude_scale = 0``);
* ``clean``: all of the above at once;
* ``true_inertia`` / ``clean_true_inertia``: ``nominal`` / ``clean`` with the mission file's
  principal moments replaced by the simulator's (sunlit) ones; the simulator's mission files are
  0.65-1.95 % off by design (twenty-ninth session: what the transverse-moment fit,
  ``recon.inertia_fit``, can at best recover).

Every pass then goes through ``recon.pipeline.run_pass`` as shipped (unknown initial attitude,
self-calibrated), and is scored against its truth (``recon.validation.score``): total 3-axis RMS,
the RMS error about each body axis, the direction of the largest-inertia axis (a spinner's spin
axis), the fraction within 3 sigma, and the fraction of samples flagged disturbed.  Prints one
table per variant and the per-seed ratio against ``nominal`` (a measurement: exit status 0).
``--estimator`` / ``--detector`` add mission-file keys to every pass, as in bench_montecarlo.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

VARIANTS = ("nominal", "no_ring", "true_reference", "no_tle_error", "no_currents", "clean", "true_inertia",
            "clean_true_inertia")
# variants that are another variant's pass with the mission file's principal moments set to the truth's
TRUE_INERTIA = {"true_inertia": "nominal", "clean_true_inertia": "clean"}


def scenario_variant(name: str, variant: str):
    """The :class:`recon.sim.scenarios.Scenario` ``name`` with the errors ``variant`` removes."""
    from recon.sim.scenarios import get

    sc = get(name)
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; choose from {', '.join(VARIANTS)}")
    variant = TRUE_INERTIA.get(variant, variant)
    rep: dict = {}
    if variant == "no_ring":
        rep["ring_current_nT"] = (0.0, 0.0)
    if variant in ("true_reference", "clean"):
        rep.update(model_error_sigma_nT=0.0, internal_core_sigma_nT=0.0, internal_crustal_Rn_nT2=0.0,
                   ring_current_nT=(0.0, 0.0))
    if variant in ("no_tle_error", "clean"):
        rep["orbit"] = dataclasses.replace(sc.orbit, tle_along_track_km=0.0, tle_cross_track_km=0.0,
                                           tle_mean_motion_sigma=0.0)
    if variant in ("no_currents", "clean"):
        rep["fac_amplitude_scale"] = 0.0
    return dataclasses.replace(sc, **rep)


def _one(scenario: str, variant: str, seed: int, duration_s: float | None, rate_hz: float | None, root: str,
         extra: tuple = (), start: str | None = None) -> dict:
    """Simulate the variant, run the pipeline, score (in a worker process)."""
    import logging

    import pyarrow.parquet as pq

    import recon.pipeline as pipeline
    from recon.config import load_mission
    from recon.sim import simulate, write_simulation
    from recon.validation import score

    logging.getLogger("recon").setLevel(logging.ERROR)
    d = Path(root) / f"{scenario}-{variant}-{seed}"
    sim = simulate(scenario_variant(scenario, variant), seed=seed, start=start, duration_s=duration_s, rate_hz=rate_hz)
    if variant in TRUE_INERTIA:
        sim = dataclasses.replace(sim, mission=dataclasses.replace(
            sim.mission, principal_inertia_kgm2=tuple(float(x) for x in sim.scenario.inertia_kgm2)))
    write_simulation(sim, d)
    if extra:
        m = d / "mission.toml"
        m.write_text(m.read_text() + "\n" + "\n".join(extra) + "\n")
    t0 = time.perf_counter()
    try:
        res = pipeline.run_pass(d / "telemetry.parquet", d / "tle.txt", d / "mission.toml", d / "out")
    except Exception as e:  # noqa: BLE001 - a failed pass is a result to report, not a crash
        return {"variant": variant, "seed": seed, "error": f"{type(e).__name__}: {str(e).splitlines()[0][:200]}"}
    run_s = time.perf_counter() - t0
    a = pq.read_table(res.attitude_path).to_pydict()
    tr = pq.read_table(d / "truth.parquet")
    q_est = np.stack([np.asarray(a[c], float) for c in ("qx", "qy", "qz", "qw")], 1)
    q_true = np.stack([tr.column(c).to_numpy() for c in ("qx", "qy", "qz", "qw")], 1)
    sig = np.stack([np.asarray(a[f"sigma_{c}_deg"], float) for c in "xyz"], 1)
    spin = int(np.argmax(load_mission(d / "mission.toml").inertia))
    s = score(q_est, q_true, sig, spin_axis=spin)
    return {"variant": variant, "seed": seed, "total_deg": s["total_rms_deg"], "axis_deg": s["axis_rms_deg"],
            "spin_axis_deg": s["spin_axis_rms_deg"], "within_3sigma": s["within_3sigma"],
            "flagged": float(np.mean(np.asarray(a["disturbed"], bool))), "run_s": run_s}


def _seeds(text: str) -> list[int]:
    if "," in text or not text.isdigit():
        return [int(x) for x in text.split(",") if x.strip()]
    return list(range(1, int(text) + 1))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="freja")
    ap.add_argument("--seeds", default="1,3,9,13,16", help="comma-separated seeds, or N for 1..N")
    ap.add_argument("--duration-s", type=float, default=600.0)
    ap.add_argument("--rate-hz", type=float, default=8.0)
    ap.add_argument("--start", default=None, help="UTC start of every pass, ISO 8601 (default: the scenario's)")
    ap.add_argument("--variants", default="nominal,no_ring,true_reference,no_currents,clean")
    ap.add_argument("--workers", type=int, default=2, help="processes (the machine has 2 shared cores)")
    ap.add_argument("--json", type=Path, default=None, help="write the per-pass numbers to this JSON file")
    for sec in ("estimator", "detector"):
        ap.add_argument(f"--{sec}", action="append", default=[], metavar="KEY=VALUE",
                        help=f"a [{sec}] key for every pass's mission file (TOML value; repeatable)")
    args = ap.parse_args(argv)
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    for v in variants:
        if v not in VARIANTS:
            ap.error(f"unknown variant {v!r}; choose from {', '.join(VARIANTS)}")
    extra: list[str] = []
    for sec in ("estimator", "detector"):
        kv = getattr(args, sec)
        if kv:
            extra.append(f"[{sec}]")
            for item in kv:
                if "=" not in item:
                    ap.error(f"--{sec} takes KEY=VALUE, got {item!r}")
                k, v = item.split("=", 1)
                extra.append(f"{k.strip()} = {v.strip()}")
    seeds = _seeds(args.seeds)
    print(f"{args.scenario}: seeds {seeds}, {args.duration_s:.0f} s at {args.rate_hz:g} Hz; variants {variants}"
          + (f"; extra keys {extra}" if extra else ""))
    with tempfile.TemporaryDirectory(prefix="bench_oracle_") as root, \
            ProcessPoolExecutor(max_workers=max(1, args.workers)) as pool:
        jobs = [(v, s, pool.submit(_one, args.scenario, v, s, args.duration_s, args.rate_hz, root, tuple(extra),
                                  args.start))
                for v in variants for s in seeds]
        rows = [f.result() for _, _, f in jobs]
    by = {(r["variant"], r["seed"]): r for r in rows}
    for v in variants:
        print(f"\n  {v}: {'seed':>4} {'total':>7} {'x':>7} {'y':>7} {'z':>7} {'spinax':>7} {'in3sig':>6} {'flagged':>7}"
              + ("" if v == "nominal" or "nominal" not in variants else f" {'total/nominal':>13}"))
        tot = []
        for s in seeds:
            r = by[(v, s)]
            if "error" in r:
                print(f"  {'':<{len(v)}}  {s:>4} {r['error']}")
                continue
            tot.append(r["total_deg"])
            ratio = ""
            nom = by.get(("nominal", s))
            if v != "nominal" and nom is not None and "error" not in nom:
                ratio = f" {r['total_deg'] / nom['total_deg']:>13.2f}"
            print(f"  {'':<{len(v)}}  {s:>4} {r['total_deg']:7.3f} " + " ".join(f"{x:7.3f}" for x in r["axis_deg"])
                  + f" {r['spin_axis_deg']:7.3f} {r['within_3sigma']:6.3f} {r['flagged']:7.3f}{ratio}")
        if tot:
            print(f"  {'':<{len(v)}}  median total {np.median(tot):.3f} deg over {len(tot)} passes")
    if args.json:
        args.json.write_text(json.dumps({"argv": sys.argv[1:], "rows": rows}, indent=1))
        print(f"\nper-pass numbers in {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
