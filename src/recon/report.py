"""Quick-look report of one pass: PNG plots and a one-page Markdown or HTML summary.

Reads a pass folder's ``attitude.parquet`` (contract columns; an optional ``cusum`` column),
``events.parquet`` and ``calibration.json``, and writes into the report folder:

* ``residuals.png`` — measured minus modelled field per body axis (nT), disturbance intervals
  shaded red, eclipse shaded grey;
* ``cusum.png`` — the CUSUM decision statistic: the pipeline's ``cusum`` column when present,
  else recomputed from the residuals with the run's ``[detector]`` sigma0/sigma1 as Page's test
  for a variance increase of Gaussian residuals (Basseville & Nikiforov 1993 sec. 2.2; Bak 1999 eqs. 7.11-7.12):
  ``s_k = 3 ln(sigma0/sigma1) + |r_k|^2 / 2 (1/sigma0^2 - 1/sigma1^2)``,
  ``g_k = max(0, g_{k-1} + s_k)`` — computed without a loop as ``S_k - min(0, min_j<=k S_j)``
  with ``S`` the cumulative sum of ``s`` (the same recursion, see :func:`cusum_variance`);
* ``attitude_sigma.png`` — 3-sigma attitude uncertainty about each body axis (deg);
* spinners: ``spin_axis.png`` — right ascension/declination (GCRS) of the body axis of largest
  inertia, and the spin-axis inertia estimate;
* gravity-gradient/free: ``lvlh.png`` — roll/pitch/yaw (3-2-1) of the body in LVLH (z nadir,
  y minus orbit normal, x completing; along-track for a circular orbit), when the orbit is
  available (``r_gcrs_km``/``v_gcrs_km_s`` given, columns ``r_gcrs_x_km``... in the attitude
  table, or an ``ephemeris.parquet`` beside it);
* ``summary.md`` or ``summary.html`` — residual RMS, fraction used, convergence, calibration,
  events, with the plots.

matplotlib runs with the Agg backend (no display needed).
"""

from __future__ import annotations

import html
import json
import math
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .errors import InputError
from .io.atomic import atomic_path, read_provenance, write_text_atomic
from .rotations import quat_rotate, quat_to_dcm


def cusum_variance(res_nT: np.ndarray, sigma0_nT: float, ratio: float = 3.0) -> np.ndarray:
    """Page's CUSUM ``g_k (N,)`` for a change of residual std from ``sigma0`` to ``ratio*sigma0``.

    ``res_nT (N,3)`` residuals; NaN rows contribute nothing. Vectorised form of
    ``g_k = max(0, g_{k-1} + s_k)``, ``g_0 = 0``: ``g_k = S_k - min(0, min_{j<=k} S_j)``.
    """
    r = np.asarray(res_nT, dtype=float)
    s0, s1 = float(sigma0_nT), float(ratio * sigma0_nT)
    r2 = np.sum(r * r, axis=1)
    s = 3.0 * math.log(s0 / s1) + 0.5 * r2 * (1.0 / s0**2 - 1.0 / s1**2)
    s = np.where(np.isfinite(s), s, 0.0)
    big_s = np.cumsum(s)
    return big_s - np.minimum(0.0, np.minimum.accumulate(big_s))


def cusum_variance_reference(res_nT: np.ndarray, sigma0_nT: float, ratio: float = 3.0) -> np.ndarray:
    """Plain recursive loop of :func:`cusum_variance` (the reference the tests compare against)."""
    s0, s1 = float(sigma0_nT), float(ratio * sigma0_nT)
    g, out = 0.0, []
    for row in np.asarray(res_nT, dtype=float):
        r2 = float(np.sum(row * row))
        s = 3.0 * math.log(s0 / s1) + 0.5 * r2 * (1.0 / s0**2 - 1.0 / s1**2)
        g = max(0.0, g + (s if math.isfinite(s) else 0.0))
        out.append(g)
    return np.array(out)


def spin_axis_radec_deg(q_gcrs_from_body: np.ndarray, axis_body: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Right ascension and declination (deg, GCRS) of a body axis ``axis_body (3,)``; ``(N,)`` each."""
    a = quat_rotate(np.asarray(q_gcrs_from_body, float), np.broadcast_to(np.asarray(axis_body, float), (len(q_gcrs_from_body), 3)))
    ra = np.degrees(np.arctan2(a[:, 1], a[:, 0])) % 360.0
    dec = np.degrees(np.arcsin(np.clip(a[:, 2], -1.0, 1.0)))
    return ra, dec


def lvlh_euler_deg(q_gcrs_from_body: np.ndarray, r_gcrs_km: np.ndarray, v_gcrs_km_s: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (deg, ``(N,3)``) of the body in LVLH, 3-2-1 sequence (yaw about z first).

    LVLH: ``z = -r/|r|`` (nadir), ``y = -(r x v)/|r x v|``, ``x = y x z``. With ``C`` the matrix
    whose columns are the LVLH axes in GCRS, ``R_lvlh_from_body = C^T R_gcrs_from_body`` and
    ``R = Rz(yaw) Ry(pitch) Rx(roll)``.
    """
    r = np.asarray(r_gcrs_km, float)
    v = np.asarray(v_gcrs_km_s, float)
    z = -r / np.linalg.norm(r, axis=1, keepdims=True)
    h = np.cross(r, v)
    y = -h / np.linalg.norm(h, axis=1, keepdims=True)
    x = np.cross(y, z)
    c = np.stack([x, y, z], axis=2)
    m = np.einsum("nji,njk->nik", c, quat_to_dcm(np.asarray(q_gcrs_from_body, float)))
    yaw = np.degrees(np.arctan2(m[:, 1, 0], m[:, 0, 0]))
    pitch = np.degrees(-np.arcsin(np.clip(m[:, 2, 0], -1.0, 1.0)))
    roll = np.degrees(np.arctan2(m[:, 2, 1], m[:, 2, 2]))
    return np.stack([roll, pitch, yaw], axis=1)


def _shade(ax, t_min: np.ndarray, flags: np.ndarray, color: str, label: str) -> None:
    f = np.asarray(flags, bool)
    if not f.any():
        return
    d = np.diff(np.concatenate([[False], f, [False]]).astype(np.int8))
    first = True
    for a, b in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1):
        ax.axvspan(t_min[a], t_min[b] if b > a else t_min[a] + 1e-3, color=color, alpha=0.25, lw=0,
                   label=label if first else None)
        first = False


def make_report(pass_dir: str | Path, out_dir: str | Path | None = None, *, summary: Mapping[str, Any] | None = None,
                fmt: str = "markdown", r_gcrs_km: np.ndarray | None = None,
                v_gcrs_km_s: np.ndarray | None = None, inertia_kgm2: np.ndarray | None = None,
                kind: str | None = None) -> Path:
    """Write the quick-look plots and summary for the pass in ``pass_dir``; returns the summary path.

    ``summary`` is the pipeline's ``PassResult.summary`` (residual RMS, fraction used,
    convergence, ...); missing numbers are computed from the products. ``kind`` and
    ``inertia_kgm2`` default to the provenance's mission configuration.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pyarrow.parquet as pq

    from .products import attitude_arrays, read_events, validate_attitude

    if fmt not in ("markdown", "html"):
        raise InputError(f"report format {fmt!r}; allowed: markdown, html")
    pdir = Path(pass_dir)
    out = Path(out_dir) if out_dir is not None else pdir / "report"
    out.mkdir(parents=True, exist_ok=True)
    apath = pdir / "attitude.parquet"
    if not apath.is_file():
        raise InputError(f"{pdir}: no attitude.parquet; the report reads a pass folder written by recon run")
    table = pq.read_table(apath)
    validate_attitude(table, str(apath))
    a = attitude_arrays(table)
    md = read_provenance(apath)
    summ = dict(summary or {})
    events = read_events(pdir / "events.parquet") if (pdir / "events.parquet").is_file() else []
    cal = json.loads((pdir / "calibration.json").read_text()) if (pdir / "calibration.json").is_file() else {}
    conf = md.get("recon:configuration") or md.get("recon:mission") or {}
    if isinstance(conf, str):
        conf = {}
    if kind is None:
        kind = summ.get("kind") or (conf.get("spacecraft", {}) or {}).get("kind") or "free"
    if inertia_kgm2 is None:
        inertia_kgm2 = (conf.get("spacecraft", {}) or {}).get("principal_inertia_kgm2")
    t_min = (a.t_ns - a.t_ns[0]) / 60e9
    t0_iso = np.datetime_as_string(np.datetime64(int(a.t_ns[0]), "ns"), unit="ms") + "Z"
    good = ~a.disturbed & np.all(np.isfinite(a.res_body_nT), axis=1)
    res_rms = float(np.sqrt(np.mean(np.sum(a.res_body_nT[good] ** 2, axis=1) / 3.0))) if good.any() else float("nan")
    plots: list[tuple[str, str]] = []

    def save(fig, name: str, caption: str) -> None:
        fig.tight_layout()
        with atomic_path(out / name) as tmp:
            fig.savefig(tmp, dpi=90, format="png")
        plt.close(fig)
        plots.append((name, caption))

    # residuals with disturbance flags shaded
    fig, ax = plt.subplots(figsize=(9, 3.6))
    for i, c in enumerate("xyz"):
        ax.plot(t_min, a.res_body_nT[:, i], lw=0.7, label=f"res_{c}")
    _shade(ax, t_min, a.disturbed, "red", "disturbed")
    _shade(ax, t_min, a.eclipse, "grey", "eclipse")
    ax.set_xlabel(f"minutes since {t0_iso}")
    ax.set_ylabel("measured - model (nT, body)")
    ax.legend(loc="upper right", fontsize=7, ncol=5)
    save(fig, "residuals.png", "Field residuals; red: disturbance flags, grey: eclipse")

    # CUSUM statistic
    if "cusum" in table.column_names:
        g = table.column("cusum").to_numpy(zero_copy_only=False).astype(float)
        src = "pipeline"
    else:
        # the detector's H0/H1 sigmas ([detector] of the run's configuration, else its defaults:
        # 10 and 100 nT, thesis sec. 7.7)
        det = dict(conf.get("detector", {}) or {})
        try:
            from .detect import DetectorOptions

            d0 = DetectorOptions()
            det.setdefault("sigma0_nT", d0.sigma0_nT)
            det.setdefault("sigma1_nT", d0.sigma1_nT)
        except ImportError:
            det.setdefault("sigma0_nT", 10.0)
            det.setdefault("sigma1_nT", 100.0)
        sigma0 = float(det["sigma0_nT"])
        ratio = float(det["sigma1_nT"]) / sigma0
        g = cusum_variance(a.res_body_nT, sigma0, ratio)
        src = f"recomputed from residuals, sigma0 = {sigma0:.3g} nT, sigma1 = {ratio * sigma0:.3g} nT"
    fig, ax = plt.subplots(figsize=(9, 3.0))
    ax.plot(t_min, g, lw=0.8, color="k")
    _shade(ax, t_min, a.disturbed, "red", "disturbed")
    ax.set_xlabel(f"minutes since {t0_iso}")
    ax.set_ylabel("CUSUM g_k")
    ax.set_title(f"CUSUM ({src})", fontsize=8)
    save(fig, "cusum.png", f"CUSUM decision statistic ({src})")

    # attitude 3-sigma bounds
    fig, ax = plt.subplots(figsize=(9, 3.0))
    for i, c in enumerate("xyz"):
        ax.plot(t_min, 3.0 * a.sigma_body_deg[:, i], lw=0.8, label=f"3 sigma_{c}")
    ax.set_xlabel(f"minutes since {t0_iso}")
    ax.set_ylabel("deg")
    ax.legend(fontsize=7)
    save(fig, "attitude_sigma.png", "Attitude uncertainty, 3 sigma about each body axis")

    notes = []
    if kind == "spinner":
        inertia = np.asarray(inertia_kgm2 if inertia_kgm2 is not None else [0, 0, 1], float)
        axis = np.eye(3)[int(np.argmax(inertia))]
        ra, dec = spin_axis_radec_deg(a.q_gcrs_from_body, axis)
        ok = np.isfinite(ra)
        ra_c = float(np.degrees(np.arctan2(np.mean(np.sin(np.radians(ra[ok]))), np.mean(np.cos(np.radians(ra[ok])))))
                     % 360.0) if ok.any() else float("nan")
        ra = np.where(ok, (ra - ra_c + 180.0) % 360.0 - 180.0 + ra_c, np.nan)  # no 0/360 jumps around the mean
        fig, axs = plt.subplots(3, 1, figsize=(9, 6), sharex=True)
        axs[0].plot(t_min, ra, lw=0.8)
        axs[0].set_ylabel("spin axis RA (deg)")
        axs[1].plot(t_min, dec, lw=0.8)
        axs[1].set_ylabel("spin axis dec (deg)")
        axs[2].plot(t_min, a.spin_inertia_kgm2, lw=0.8)
        axs[2].set_ylabel("I_spin (kg m^2)")
        axs[2].set_xlabel(f"minutes since {t0_iso}")
        save(fig, "spin_axis.png", f"Spin axis (body {'xyz'[int(np.argmax(inertia))]}) in GCRS and spin inertia")
        summ.setdefault("spin_axis_ra_deg_mean", ra_c)
        summ.setdefault("spin_axis_dec_deg_mean", float(np.nanmean(dec)))
    else:
        r, v = r_gcrs_km, v_gcrs_km_s
        if r is None and "r_gcrs_x_km" in table.column_names:
            r = np.stack([table.column(f"r_gcrs_{c}_km").to_numpy() for c in "xyz"], 1)
            v = np.stack([table.column(f"v_gcrs_{c}_km_s").to_numpy() for c in "xyz"], 1)
        elif r is None and (pdir / "ephemeris.parquet").is_file():
            e = pq.read_table(pdir / "ephemeris.parquet")
            r = np.stack([e.column(f"r_gcrs_{c}_km").to_numpy() for c in "xyz"], 1)
            v = np.stack([e.column(f"v_gcrs_{c}_km_s").to_numpy() for c in "xyz"], 1)
        if r is not None and len(r) == len(a.t_ns):
            e3 = lvlh_euler_deg(a.q_gcrs_from_body, r, v)
            fig, ax = plt.subplots(figsize=(9, 3.4))
            for i, nm in enumerate(("roll", "pitch", "yaw")):
                ax.plot(t_min, e3[:, i], lw=0.8, label=nm)
            ax.set_ylabel("deg (LVLH, 3-2-1)")
            ax.set_xlabel(f"minutes since {t0_iso}")
            ax.legend(fontsize=7)
            save(fig, "lvlh.png", "Roll/pitch/yaw of the body in LVLH")
        else:
            notes.append("LVLH angles not plotted: no orbit (r_gcrs/v_gcrs) available beside the attitude")

    # numbers a flight-dynamics engineer checks first
    n = len(a.t_ns)
    rows = [
        ("satellite", summ.get("satellite", md.get("recon:satellite", ""))),
        ("first sample (UTC)", t0_iso),
        ("duration (s)", f"{(a.t_ns[-1] - a.t_ns[0]) / 1e9:.1f}"),
        ("samples", str(n)),
        ("residual RMS (nT per axis, undisturbed)", _num(summ.get("residual_rms_nT", res_rms))),
        ("fraction used", _num(summ.get("fraction_used", float(np.mean(~a.disturbed)) if n else float("nan")))),
        ("converged", str(summ.get("converged", summ.get("convergence", "n/a")))),
        ("disturbed samples", f"{int(a.disturbed.sum())}"),
        ("eclipse samples", f"{int(a.eclipse.sum())}"),
        ("median 3-sigma attitude (deg)", _num(float(np.nanmedian(3 * np.max(a.sigma_body_deg, axis=1))))),
    ]
    orbit = summ.get("orbit_number", summ.get("orbit"))
    if orbit is not None:
        rows.insert(2, ("orbit", str(orbit)))
    for k in ("gain_nT_per_unit", "offset_units", "offset_sigma_units", "residual_rms_nT"):
        if k in cal:
            rows.append((f"calibration {k}", _fmtval(cal[k])))
    kinds: dict[str, int] = {}
    for e in events:
        kinds[e.kind] = kinds.get(e.kind, 0) + 1
    rows.append(("events", ", ".join(f"{k}: {v}" for k, v in sorted(kinds.items())) or "none"))
    title = f"recon quick-look: {rows[0][1] or 'pass'} {t0_iso}"
    if fmt == "markdown":
        lines = [f"# {title}", "", "| quantity | value |", "|---|---|"]
        lines += [f"| {k} | {v} |" for k, v in rows]
        lines += [""] + [f"> {x}" for x in notes] + [""]
        for name, cap in plots:
            lines += [f"![{cap}]({name})", ""]
        path = out / "summary.md"
        write_text_atomic(path, "\n".join(lines))
    else:
        body = "".join(f"<tr><td>{html.escape(str(k))}</td><td>{html.escape(str(v))}</td></tr>" for k, v in rows)
        imgs = "".join(f'<figure><img src="{n_}" alt="{html.escape(c)}"><figcaption>{html.escape(c)}</figcaption></figure>'
                       for n_, c in plots)
        nts = "".join(f"<p><em>{html.escape(x)}</em></p>" for x in notes)
        page = (f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
                "<style>body{font-family:sans-serif;max-width:60em}td{padding:2px 8px;border-bottom:1px solid #ddd}"
                "img{max-width:100%}</style></head>"
                f"<body><h1>{html.escape(title)}</h1><table>{body}</table>{nts}{imgs}</body></html>\n")
        path = out / "summary.html"
        write_text_atomic(path, page)
    return path


def _num(x: Any) -> str:
    try:
        f = float(x)
    except (TypeError, ValueError):
        return str(x)
    return "n/a" if not math.isfinite(f) else f"{f:.4g}"


def _fmtval(v: Any) -> str:
    a = np.asarray(v, dtype=float) if not isinstance(v, str) else None
    if a is None:
        return v
    return np.array2string(a, precision=4, separator=", ", suppress_small=True).replace("\n", "")
