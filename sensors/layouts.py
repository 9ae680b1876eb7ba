"""Anchor layouts: the papers' anchors and plain CSV / JSON / TOML layout files.

A layout is a list of anchors: ``id`` (positive int), ``x, y, z`` in metres (world frame),
optional ``freq_hz`` (the emitter's modulation frequency, FDMA). Files:

CSV, with a header line naming at least ``id,x,y,z`` (``freq_hz`` optional)::

    id,x,y,z,freq_hz
    1,3.557,5.533,2.275,6000

JSON: ``{"anchors": [{"id": 1, "x": 3.557, "y": 5.533, "z": 2.275, "freq_hz": 6000}]}``
TOML: ``[[anchors]]`` tables with the same keys.

A malformed file (missing column, non-numeric or non-finite value, duplicate id) raises
:class:`~lumenpose.sensors.errors.LayoutError` whose message names the line (CSV) or entry.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import LayoutError

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    tomllib = None  # type: ignore[assignment]

_MM = 1e-3

# seed 000 Table 2: a 6 x 6 grid; the paper prints the grid coordinates to 2 decimals
_CCD_GRID_MM = (416.66, 1250.00, 2083.33, 2916.66, 3750.00, 4583.33)

# seed 001 Table 1: index, frequency (kHz), x, y, z (mm)
_PSD_TABLE1 = (
    (1, 6.0, 3557.0, 5533.0, 2275.0),
    (2, 8.0, 3758.0, 4893.0, 2274.0),
    (3, 10.0, 3235.0, 4395.0, 2274.0),
    (4, 14.0, 4377.0, 4642.0, 2271.0),
)


@dataclass(frozen=True)
class Layout:
    """Anchor ids (N,), positions (N, 3) in metres, optional frequencies (N,) in Hz (NaN: none)."""

    ids: np.ndarray
    positions_m: np.ndarray
    freqs_hz: np.ndarray

    def __post_init__(self) -> None:
        ids = np.asarray(self.ids, dtype=np.int64)
        pos = np.asarray(self.positions_m, dtype=float)
        fr = np.asarray(self.freqs_hz, dtype=float)
        if pos.ndim != 2 or pos.shape[1] != 3 or ids.shape != (pos.shape[0],):
            raise LayoutError(
                f"layout needs ids (N,) and positions (N, 3), got {ids.shape}, {pos.shape}"
            )
        if fr.shape != ids.shape:
            raise LayoutError("freqs_hz must have one entry per anchor")
        if not np.all(np.isfinite(pos)):
            raise LayoutError("layout positions must be finite")
        if len(set(ids.tolist())) != len(ids):
            raise LayoutError("layout has duplicate anchor ids")
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "positions_m", pos)
        object.__setattr__(self, "freqs_hz", fr)

    def __len__(self) -> int:
        return len(self.ids)

    def position(self, anchor_id: int) -> np.ndarray:
        """World position (m) of one anchor; unknown ids raise ``KeyError`` naming the id."""
        k = np.flatnonzero(self.ids == anchor_id)
        if k.size == 0:
            raise KeyError(f"unknown anchor id {anchor_id}")
        return self.positions_m[k[0]].copy()

    def positions_by_id(self) -> dict[int, np.ndarray]:
        """``{anchor id: world position (m)}`` (the arrays are rows of ``positions_m``)."""
        return {int(i): p for i, p in zip(self.ids, self.positions_m, strict=True)}

    def entries(self) -> list[dict]:
        """One dict per anchor: ``id, x, y, z`` (m) and ``freq_hz`` where known."""
        out = []
        for aid, p, f in zip(self.ids, self.positions_m, self.freqs_hz, strict=True):
            e = {"id": int(aid), "x": float(p[0]), "y": float(p[1]), "z": float(p[2])}
            if np.isfinite(f):
                e["freq_hz"] = float(f)
            out.append(e)
        return out

    def index(self, anchor_id: int) -> int:
        k = np.flatnonzero(self.ids == anchor_id)
        if k.size == 0:
            raise KeyError(f"unknown anchor id {anchor_id}")
        return int(k[0])


def ccd_paper_anchors() -> np.ndarray:
    """Seed 000 Table 2 in metres, shape (36, 3); row k is anchor A_{k+1}.

    The anchors form a 6 x 6 grid (x fastest) on the ceiling at z = 3000 mm, with the
    grid values as the paper prints them (416.66, 1250.00, ...; 5000/12 rounded down).
    """
    g = np.array(_CCD_GRID_MM) * _MM
    return np.array([[x, y, 3.0] for y in g for x in g])


def psd_paper_emitters() -> np.ndarray:
    """Seed 001 Table 1 emitter positions in metres, shape (4, 3); row k is emitter k+1."""
    return np.array([r[2:] for r in _PSD_TABLE1]) * _MM


def psd_paper_frequencies_hz() -> np.ndarray:
    """Seed 001 Table 1 modulation frequencies (Hz): 6, 8, 10, 14 kHz."""
    return np.array([r[1] for r in _PSD_TABLE1]) * 1e3


def ccd_paper_layout() -> Layout:
    pos = ccd_paper_anchors()
    return Layout(np.arange(1, len(pos) + 1), pos, np.full(len(pos), np.nan))


def psd_paper_layout() -> Layout:
    return Layout(np.arange(1, 5), psd_paper_emitters(), psd_paper_frequencies_hz())


# -- files -------------------------------------------------------------------------------------
def ceiling_grid(
    spacing_m: float = 0.5, size_m: float = 7.0, height_m: float = 4.0, origin_m=(0.0, 0.0)
) -> Layout:
    """Anchors on a square ceiling grid: ``size_m`` wide, ``spacing_m`` apart, at
    ``height_m``, from ``origin_m`` (x, y); ids row by row from 1."""
    n = int(round(size_m / spacing_m)) + 1
    g = np.arange(n) * spacing_m
    pos = np.array([[origin_m[0] + x, origin_m[1] + y, height_m] for y in g for x in g])
    return Layout(np.arange(1, len(pos) + 1), pos, np.full(len(pos), np.nan))


def sparse_room(center_m=(2.5, 2.5), spacing_m: float = 2.0, height_m: float = 3.0) -> Layout:
    """Eight ceiling anchors: a 3 x 3 grid ``spacing_m`` apart around ``center_m`` without
    its middle one, at ``height_m``."""
    cx, cy = center_m
    pos = [
        [cx + i * spacing_m, cy + j * spacing_m, height_m]
        for j in (-1, 0, 1)
        for i in (-1, 0, 1)
        if (i, j) != (0, 0)
    ]
    return Layout(np.arange(1, 9), np.array(pos), np.full(8, np.nan))


def _parse_rows(rows: list[tuple[str, dict]]) -> Layout:
    ids: list[int] = []
    pos: list[list[float]] = []
    fr: list[float] = []
    seen: dict[int, str] = {}
    for where, row in rows:
        try:
            missing = [k for k in ("id", "x", "y", "z") if k not in row or row[k] in ("", None)]
            if missing:
                raise LayoutError(f"{where}: missing {', '.join(missing)}")
            raw_id = row["id"]
            if isinstance(raw_id, float) and not raw_id.is_integer():
                raise ValueError
            aid = int(str(raw_id).strip())
            if aid <= 0:
                raise LayoutError(f"{where}: anchor id must be a positive integer, got {aid}")
        except ValueError as exc:
            if isinstance(exc, LayoutError):
                raise
            raise LayoutError(f"{where}: id {row.get('id')!r} is not an integer") from None
        vals = []
        for k in ("x", "y", "z"):
            try:
                v = float(row[k])
            except (TypeError, ValueError):
                raise LayoutError(f"{where}: {k} = {row[k]!r} is not a number") from None
            if not math.isfinite(v):
                raise LayoutError(f"{where}: {k} = {row[k]!r} is not finite")
            vals.append(v)
        f = row.get("freq_hz", None)
        if f in ("", None):
            fv = float("nan")
        else:
            try:
                fv = float(f)
            except (TypeError, ValueError):
                raise LayoutError(f"{where}: freq_hz = {f!r} is not a number") from None
            if not (math.isfinite(fv) and fv > 0):
                raise LayoutError(f"{where}: freq_hz = {f!r} must be a positive number")
        if aid in seen:
            raise LayoutError(f"{where}: duplicate anchor id {aid} (first at {seen[aid]})")
        seen[aid] = where
        ids.append(aid)
        pos.append(vals)
        fr.append(fv)
    if not ids:
        raise LayoutError("layout file has no anchors")
    return Layout(np.array(ids), np.array(pos), np.array(fr))


def parse_csv(text: str, name: str = "<csv>") -> Layout:
    reader = csv.reader(io.StringIO(text))
    header = None
    rows = []
    for lineno, rec in enumerate(reader, start=1):
        if not rec or all(not c.strip() for c in rec) or rec[0].lstrip().startswith("#"):
            continue
        if header is None:
            header = [c.strip().lower() for c in rec]
            missing = [k for k in ("id", "x", "y", "z") if k not in header]
            if missing:
                raise LayoutError(
                    f"{name} line {lineno}: header lacks column(s) {', '.join(missing)}"
                )
            continue
        if len(rec) != len(header):
            raise LayoutError(f"{name} line {lineno}: {len(rec)} fields, header has {len(header)}")
        rows.append(
            (f"{name} line {lineno}", dict(zip(header, (c.strip() for c in rec), strict=True)))
        )
    if header is None:
        raise LayoutError(f"{name}: empty file (no header line)")
    return _parse_rows(rows)


def _parse_entries(doc: dict, name: str) -> Layout:
    if not isinstance(doc, dict) or not isinstance(doc.get("anchors"), list):
        raise LayoutError(f"{name}: expected a top-level 'anchors' list")
    rows = []
    for k, e in enumerate(doc["anchors"], start=1):
        if not isinstance(e, dict):
            raise LayoutError(f"{name} anchor entry {k}: not a table/object")
        rows.append((f"{name} anchor entry {k}", e))
    return _parse_rows(rows)


def load_layout(path: str | Path) -> Layout:
    """Read a layout from ``.csv``, ``.json`` or ``.toml`` (by suffix)."""
    path = Path(path)
    text = path.read_text()
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return parse_csv(text, path.name)
    if suffix == ".json":
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise LayoutError(f"{path.name} line {exc.lineno}: invalid JSON ({exc.msg})") from None
        return _parse_entries(doc, path.name)
    if suffix == ".toml":
        if tomllib is None:  # pragma: no cover
            raise LayoutError("reading TOML needs Python >= 3.11")
        try:
            doc = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise LayoutError(f"{path.name}: invalid TOML ({exc})") from None
        return _parse_entries(doc, path.name)
    raise LayoutError(f"{path.name}: unknown layout format {suffix!r} (use .csv/.json/.toml)")


def save_layout(layout: Layout, path: str | Path) -> None:
    """Write ``layout`` as ``.csv``, ``.json`` or ``.toml`` (by suffix); round-trips exactly."""
    path = Path(path)
    suffix = path.suffix.lower()
    entries = layout.entries()
    if suffix == ".csv":
        out = io.StringIO()
        w = csv.writer(out, lineterminator="\n")
        w.writerow(["id", "x", "y", "z", "freq_hz"])
        for e in entries:
            w.writerow(
                [
                    e["id"],
                    repr(e["x"]),
                    repr(e["y"]),
                    repr(e["z"]),
                    repr(e["freq_hz"]) if "freq_hz" in e else "",
                ]
            )
        path.write_text(out.getvalue())
    elif suffix == ".json":
        path.write_text(json.dumps({"anchors": entries}, indent=1) + "\n")
    elif suffix == ".toml":
        parts = []
        for e in entries:
            parts.append("[[anchors]]\n" + "".join(f"{k} = {v!r}\n" for k, v in e.items()))
        path.write_text("\n".join(parts))
    else:
        raise LayoutError(f"{path.name}: unknown layout format {suffix!r} (use .csv/.json/.toml)")
