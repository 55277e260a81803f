"""CCSDS Attitude Ephemeris Message (AEM) writer and reader, ADM 504.0-B-2 (issue 2), KVN.

What we write (``CCSDS_AEM_VERS = 2.0``)::

    META_START
    OBJECT_NAME   = FREJA
    OBJECT_ID     = 1992-064A            international designator (from the TLE), or UNKNOWN
    CENTER_NAME   = EARTH
    REF_FRAME_A   = ICRF                 or EME2000 (see below)
    REF_FRAME_B   = SC_BODY_1
    TIME_SYSTEM   = UTC
    START_TIME / STOP_TIME
    ATTITUDE_TYPE = QUATERNION/ANGVEL    data line: EPOCH Q1 Q2 Q3 QC ANGVEL_X ANGVEL_Y ANGVEL_Z
    ANGVEL_FRAME  = SC_BODY_1            angular velocity components in the body frame, deg/s
    META_STOP

ADM issue 2 dropped issue 1's ``ATTITUDE_DIR`` and ``QUATERNION_TYPE`` keywords (table 4-3 has
neither): the scalar QC is always last (table 4-4) and the quaternion is always "from frame A
to frame B".

**Direction.** ADM annex F2.1 defines the quaternion "from frame A to frame B" as the rotation
that carries the basis vectors of A onto those of B, with ``X_B = M_BA X_A`` and ``M_BA`` the
transpose of the active rotation matrix of ``(Q1, Q2, Q3, QC)``. recon's product quaternion
``q_gcrs_from_body`` satisfies ``v_gcrs = R(q) v_body``: ``R(q)`` carries the GCRS basis onto the
body basis (its columns are the body axes in GCRS) and ``R(q)^T = M_body,gcrs``. So with
``REF_FRAME_A = ICRF`` and ``REF_FRAME_B = SC_BODY_1`` the AEM quaternion **is** recon's
``(qx, qy, qz, qw)``, component for component; no inversion. The tests check this against the
standard's own worked examples (annex F2.2, 90 deg about Z; annex F5.4, the spinner example).

**Frames.** GCRS axes are ICRS axes (IAU 2000 B1.3), so ``ICRF`` is written by default. With
``ref_frame="EME2000"`` the quaternion is rotated by the IAU 2006 frame bias matrix
(``erfa.bp06``: ``v_J2000 = B v_GCRS``, about 23 mas), so the file is exact for either frame.

**Angular velocity.** Annex F4: "from A to B" is the rate of frame B with respect to frame A,
here the body rate w.r.t. inertial space, components in SC_BODY_1, converted rad/s -> deg/s
(section 4.2.4.6).

Rows with non-finite values are left out (KVN cannot carry NaN); a telemetry gap longer than
``split_gap_s`` starts a new segment, which per 4.2.4.8.3 tells the reader not to interpolate
across it.
"""

from __future__ import annotations

import datetime as _dt
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import InputError
from ..rotations import dcm_to_quat, quat_multiply, quat_normalize, quat_positive
from .atomic import write_text_atomic

AEM_VERSION = "2.0"
REF_FRAMES_A = ("ICRF", "EME2000")
DATA_COLUMNS = ("EPOCH", "Q1", "Q2", "Q3", "QC", "ANGVEL_X", "ANGVEL_Y", "ANGVEL_Z")


def iso_utc(t_ns: int) -> str:
    """CCSDS ASCII time code A (``YYYY-MM-DDThh:mm:ss.fffffffff``) of UTC ns, exact to 1 ns."""
    t = int(t_ns)
    s, ns = divmod(t, 1_000_000_000)
    d = _dt.datetime(1970, 1, 1) + _dt.timedelta(seconds=s)
    return d.strftime("%Y-%m-%dT%H:%M:%S") + f".{ns:09d}"


_EPOCH_RE = re.compile(r"^(\d{4})-(\d{2})-(\d{2})T(\d{2}):(\d{2}):(\d{2})(?:\.(\d+))?Z?$")
_DOY_RE = re.compile(r"^(\d{4})-(\d{3})T(\d{2}):(\d{2}):(\d{2})(?:\.(\d+))?Z?$")


def parse_epoch(text: str, where: str = "") -> int:
    """UTC ns of a CCSDS epoch (``YYYY-MM-DDThh:mm:ss[.f]`` or day-of-year ``YYYY-DDDThh:mm:ss[.f]``)."""
    s = text.strip()
    m = _EPOCH_RE.match(s)
    if m:
        y, mo, d, hh, mm, ss, frac = m.groups()
        base = _dt.datetime(int(y), int(mo), int(d), int(hh), int(mm))
    else:
        m = _DOY_RE.match(s)
        if not m:
            raise InputError(f"{where}: epoch {text!r} is not a CCSDS time (YYYY-MM-DDThh:mm:ss.f)")
        y, doy, hh, mm, ss, frac = m.groups()
        base = _dt.datetime(int(y), 1, 1, int(hh), int(mm)) + _dt.timedelta(days=int(doy) - 1)
    if int(ss) >= 60:
        raise InputError(f"{where}: epoch {text!r} falls in a leap second, which UTC ns cannot hold")
    secs = int((base - _dt.datetime(1970, 1, 1)).total_seconds()) + int(ss)
    ns = int((frac or "0")[:9].ljust(9, "0"))
    return secs * 1_000_000_000 + ns


def frame_bias_quat() -> np.ndarray:
    """Scalar-last quaternion of the IAU 2006 frame bias ``B`` (``v_J2000 = B v_GCRS``)."""
    import erfa

    rb, _, _ = erfa.bp06(2451545.0, 0.0)
    return dcm_to_quat(np.asarray(rb))


@dataclass(frozen=True)
class AemSegment:
    """One AEM segment: metadata (keyword -> value) and arrays.

    ``t_ns (N,)`` UTC ns; ``q_a_to_b (N,4)`` scalar-last "from frame A to frame B" (for
    A = ICRF, B = SC_BODY_1 this is recon's ``q_gcrs_from_body``); ``angvel_deg_s (N,3)`` or None.
    """

    metadata: dict[str, str]
    t_ns: np.ndarray
    q_a_to_b: np.ndarray
    angvel_deg_s: np.ndarray | None


@dataclass(frozen=True)
class Aem:
    """A parsed AEM: header keywords and segments."""

    header: dict[str, str]
    segments: list[AemSegment] = field(default_factory=list)


def _fmt(x: float) -> str:
    # 16 significant digits: the ODM/ADM numeric representation limit, exact to ~1e-16 rel.
    return f"{x:.15e}"


def format_aem(
    t_ns: np.ndarray,
    q_gcrs_from_body: np.ndarray,
    w_body_rad_s: np.ndarray | None = None,
    *,
    object_name: str,
    object_id: str = "UNKNOWN",
    ref_frame: str = "ICRF",
    originator: str = "RECON",
    message_id: str | None = None,
    comments: Sequence[str] = (),
    creation_ns: int | None = None,
    split_gap_s: float | None = None,
) -> str:
    """The KVN text of an AEM for one pass.

    ``t_ns (N,)`` increasing UTC ns; ``q_gcrs_from_body (N,4)`` scalar-last with
    ``R.apply(v_body) = v_gcrs``; ``w_body_rad_s (N,3)`` body rates w.r.t. inertial, body frame
    (omit for ``ATTITUDE_TYPE = QUATERNION``). ``ref_frame`` is ``ICRF`` (= GCRS axes) or
    ``EME2000`` (frame bias applied).
    """
    if ref_frame not in REF_FRAMES_A:
        raise InputError(f"AEM: ref_frame {ref_frame!r} not supported; allowed: {', '.join(REF_FRAMES_A)}")
    t = np.asarray(t_ns, dtype=np.int64)
    q = np.asarray(q_gcrs_from_body, dtype=float)
    if q.shape != (t.size, 4):
        raise InputError(f"AEM: quaternions must have shape ({t.size}, 4), got {q.shape}")
    w = None if w_body_rad_s is None else np.asarray(w_body_rad_s, dtype=float)
    if w is not None and w.shape != (t.size, 3):
        raise InputError(f"AEM: angular velocities must have shape ({t.size}, 3), got {w.shape}")
    ok = np.all(np.isfinite(q), axis=1) & (np.linalg.norm(np.nan_to_num(q), axis=1) > 0)
    if w is not None:
        ok &= np.all(np.isfinite(w), axis=1)
    t, q = t[ok], q[ok]
    if w is not None:
        w = w[ok]
    if t.size == 0:
        raise InputError("AEM: no sample has a finite attitude; nothing to export")
    if np.any(np.diff(t) <= 0):
        raise InputError("AEM: epochs must be strictly increasing (ADM 4.2.4.8.1); sort and de-duplicate first")
    q = quat_positive(quat_normalize(q))
    if ref_frame == "EME2000":
        q = quat_positive(quat_multiply(frame_bias_quat(), q))
    w_deg = None if w is None else np.degrees(w)

    # segment boundaries at gaps (4.2.4.8.3: do not interpolate across a new metadata block)
    cuts = [0]
    if split_gap_s is not None and t.size > 1:
        cuts += (np.flatnonzero(np.diff(t) > split_gap_s * 1e9) + 1).tolist()
    cuts.append(t.size)

    created = creation_ns if creation_ns is not None else _dt.datetime.now(_dt.timezone.utc).timestamp() * 1e9
    lines = [f"CCSDS_AEM_VERS = {AEM_VERSION}"]
    lines += [f"COMMENT {c}" for c in comments]
    lines.append(f"CREATION_DATE = {iso_utc(int(created))[:23]}")
    lines.append(f"ORIGINATOR = {originator}")
    if message_id:
        lines.append(f"MESSAGE_ID = {message_id}")
    kind = "QUATERNION/ANGVEL" if w is not None else "QUATERNION"
    for a, b in zip(cuts[:-1], cuts[1:]):
        lines += ["", "META_START",
                  f"OBJECT_NAME = {object_name}",
                  f"OBJECT_ID = {object_id}",
                  "CENTER_NAME = EARTH",
                  f"REF_FRAME_A = {ref_frame}",
                  "REF_FRAME_B = SC_BODY_1",
                  "TIME_SYSTEM = UTC",
                  f"START_TIME = {iso_utc(t[a])}",
                  f"STOP_TIME = {iso_utc(t[b - 1])}",
                  f"ATTITUDE_TYPE = {kind}"]
        if w is not None:
            lines.append("ANGVEL_FRAME = SC_BODY_1")
        lines += ["META_STOP", "", "DATA_START"]
        for i in range(a, b):
            vals = [_fmt(v) for v in q[i]]
            if w_deg is not None:
                vals += [_fmt(v) for v in w_deg[i]]
            lines.append(iso_utc(t[i]) + " " + " ".join(vals))
        lines.append("DATA_STOP")
    return "\n".join(lines) + "\n"


def write_aem(path: str | Path, t_ns, q_gcrs_from_body, w_body_rad_s=None, **kw) -> None:
    """Write :func:`format_aem` text atomically to ``path``."""
    write_text_atomic(path, format_aem(t_ns, q_gcrs_from_body, w_body_rad_s, **kw))


def aem_from_attitude(attitude_path: str | Path, out_path: str | Path, *, object_name: str | None = None,
                      object_id: str | None = None, **kw) -> None:
    """Export an ``attitude.parquet`` product as an AEM (object name/id from its provenance if not given)."""
    from ..products import read_attitude

    prod, md = read_attitude(attitude_path)
    name = object_name or str(md.get("recon:satellite", "UNKNOWN"))
    oid = object_id or international_designator(md.get("recon:tle")) or "UNKNOWN"
    write_aem(out_path, prod.t_ns, prod.q_gcrs_from_body, prod.w_body_rad_s, object_name=name, object_id=oid,
              comments=kw.pop("comments", (f"recon attitude product {Path(attitude_path).name}",)), **kw)


def international_designator(tle_text: str | None) -> str | None:
    """``YYYY-NNNP`` from line 1 (columns 10-17) of a TLE, or None."""
    if not tle_text:
        return None
    for ln in str(tle_text).splitlines():
        if ln.startswith("1 ") and len(ln) >= 17:
            d = ln[9:17].strip()
            m = re.match(r"^(\d{2})(\d{3})([A-Z]{1,3})$", d)
            if m:
                yy = int(m.group(1))
                return f"{1900 + yy if yy >= 57 else 2000 + yy}-{m.group(2)}{m.group(3)}"
    return None


def read_aem(path: str | Path) -> Aem:
    """Parse a KVN AEM (issue 1 or 2; QUATERNION, QUATERNION/ANGVEL) into :class:`Aem`.

    Issue-1 files with ``QUATERNION_TYPE = FIRST`` are reordered to scalar-last, and
    ``ATTITUDE_DIR = B2A`` is inverted, so ``q_a_to_b`` always means "from A to B".
    Errors name the file and line.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise InputError(f"cannot read AEM {p}: {e.strerror}") from None
    header: dict[str, str] = {}
    segments: list[AemSegment] = []
    meta: dict[str, str] | None = None
    rows: list[tuple[int, list[float]]] = []
    state = "header"
    for lineno, raw in enumerate(text.splitlines(), 1):
        where = f"{p}:{lineno}"
        line = raw.strip()
        if not line or line.startswith("COMMENT"):
            continue
        if line == "META_START":
            meta, state = {}, "meta"
            continue
        if line == "META_STOP":
            state = "between"
            continue
        if line == "DATA_START":
            if meta is None:
                raise InputError(f"{where}: DATA_START without a preceding metadata block")
            rows, state = [], "data"
            continue
        if line == "DATA_STOP":
            segments.append(_segment(meta, rows, where))
            meta, state = None, "header_done"
            continue
        if state == "data":
            tok = line.split()
            try:
                rows.append((parse_epoch(tok[0], where), [float(x) for x in tok[1:]]))
            except ValueError:
                raise InputError(f"{where}: data line has a value that is not a number: {line!r}") from None
            continue
        if "=" not in line:
            raise InputError(f"{where}: expected KEYWORD = value, got {line!r}")
        k, v = (s.strip() for s in line.split("=", 1))
        (meta if state == "meta" and meta is not None else header)[k] = v
    if state == "data":
        raise InputError(f"{p}: file ends inside a data block (missing DATA_STOP)")
    if "CCSDS_AEM_VERS" not in header:
        raise InputError(f"{p}: not an AEM (no CCSDS_AEM_VERS in the header)")
    return Aem(header=header, segments=segments)


def _segment(meta: dict[str, str], rows: list[tuple[int, list[float]]], where: str) -> AemSegment:
    kind = meta.get("ATTITUDE_TYPE", "").upper()
    if kind not in ("QUATERNION", "QUATERNION/ANGVEL"):
        raise InputError(f"{where}: ATTITUDE_TYPE {kind!r} not supported; allowed: QUATERNION, QUATERNION/ANGVEL")
    width = 4 if kind == "QUATERNION" else 7
    for _, vals in rows:
        if len(vals) != width:
            raise InputError(f"{where}: a {kind} data line needs {width} numbers after the epoch, got {len(vals)}")
    t = np.array([r[0] for r in rows], dtype=np.int64)
    v = np.array([r[1] for r in rows], dtype=float).reshape(len(rows), width)
    q = v[:, :4]
    if meta.get("QUATERNION_TYPE", "LAST").upper() == "FIRST":  # issue-1 files
        q = q[:, [1, 2, 3, 0]]
    if meta.get("ATTITUDE_DIR", "A2B").upper() == "B2A":
        q = q * np.array([-1.0, -1.0, -1.0, 1.0])
    w = v[:, 4:7] if width == 7 else None
    if np.any(np.abs(np.linalg.norm(q, axis=1) - 1.0) > 1e-6):
        raise InputError(f"{where}: a quaternion in this block is not of unit norm")
    return AemSegment(metadata=dict(meta), t_ns=t, q_a_to_b=q, angvel_deg_s=w)


def to_q_gcrs_from_body(seg: AemSegment) -> np.ndarray:
    """recon's ``q_gcrs_from_body (N,4)`` from a segment with REF_FRAME_A ICRF/EME2000, B = body."""
    a = seg.metadata.get("REF_FRAME_A", "").upper()
    if a not in REF_FRAMES_A:
        raise InputError(f"AEM segment REF_FRAME_A = {a!r}; recon reads only {', '.join(REF_FRAMES_A)}")
    q = seg.q_a_to_b
    if a == "EME2000":
        fb = frame_bias_quat()
        q = quat_multiply(fb * np.array([-1.0, -1.0, -1.0, 1.0]), q)
    return quat_positive(q)


__all__ = ["format_aem", "write_aem", "read_aem", "aem_from_attitude", "to_q_gcrs_from_body", "Aem",
           "AemSegment", "iso_utc", "parse_epoch", "frame_bias_quat", "international_designator"]
