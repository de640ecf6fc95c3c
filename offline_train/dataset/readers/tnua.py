"""TNUA annotations (DESIGN.md §8): string, position and finger by ten violinists per piece.

One CSV per (violinist, piece), named ``vio<N>_<piece>.csv``, one row per
note, columns ``pitch,start,duration,beat_type,string,position,finger``
(``../shared/data/tnua/COLUMNS.md``). ``start`` is in beats within the bar
(negative: beats of the incomplete first bar before its downbeat) and there is
no bar column: a bar begins where ``start`` runs backwards, or where it
repeats on a string (or pitch) already sounding at that start — one string
cannot play two notes — or with another duration: a repeated start is a
double stop only on another string and with the same duration (as 99 % of
the YTVF double stops are; this keeps the ten annotators' bars in step where
a single-note bar is followed by a downbeat on a different string).
Bar lengths are then inferred as for YTVF
(:func:`offline_train.dataset.readers.ytvf.infer_bar_lengths`).

No bowing: every note has ``bow=None`` and ``slurred=False`` (the planner
plans the bowing). String 0 (unknown) → string ``None`` (position and finger
kept; the string is taken from pitch, position and finger when exactly one
fits), recorded as a repair; position 0 → ``None``. Pitch and fingering
checks and repairs are those of the YTVF reader.

One piece is annotated by ten players: split data by piece
(:func:`tnua_piece_groups`), never by file.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..score import Note, Piece, PieceError
from .ytvf import (
    FILE_STRING_CODES,
    FINGER_MAX,
    POSITION_CLASSES,
    TIME_TOL_BEATS,
    bar_meta,
    bar_table,
    check_fingering,
    check_pitch,
    count_double_stops,
    infer_bar_lengths,
    parse_int,
    parse_number,
    read_table,
    trim_string_overlaps,
)

COLUMNS = ("pitch", "start", "duration", "beat_type", "string", "position", "finger")
FILE_NAME = re.compile(r"^vio(?P<annotator>\d+)_(?P<piece>.+)$")  # file stem: vio<N>_<piece>
UNKNOWN_STRING = 0
UNKNOWN_POSITION = 0
BEAT_TYPES = range(0, 7)  # 0 N/A, 1 whole, 2 half, 3 quarter, 4 8th, 5 16th, 6 32nd


def _parse_name(path: Path) -> tuple[str, int]:
    m = FILE_NAME.match(path.stem)
    if m is None:
        raise PieceError(f"{path}: expected a TNUA file name vio<N>_<piece>.csv, got {path.name}")
    return m["piece"], int(m["annotator"])


def list_tnua(directory: Path) -> list[Path]:
    """The TNUA CSV files of ``directory``, sorted by name (COLUMNS.md and other files left out)."""
    d = Path(directory)
    if not d.is_dir():
        raise FileNotFoundError(f"expected a directory of TNUA .csv files, got {d}")
    return sorted(p for p in d.iterdir() if p.suffix.lower() == ".csv" and p.is_file())


def tnua_piece_groups(directory: Path) -> dict[str, list[Path]]:
    """Piece name (e.g. ``"bach2"``) → its files, one per violinist, in violinist order (vio1 … vio10).

    Raises :class:`PieceError` for a ``.csv`` whose name is not ``vio<N>_<piece>.csv``.
    """
    groups: dict[str, list[tuple[int, Path]]] = {}
    for p in list_tnua(directory):
        piece, annotator = _parse_name(p)
        groups.setdefault(piece, []).append((annotator, p))
    return {k: [p for _, p in sorted(v)] for k, v in sorted(groups.items())}


def _parse_row(path: Path, line: int, cells: list[str], repairs: list[str], strict: bool,
               ) -> tuple[float, Note]:
    where = f"{path.name} row {line}"
    num = dict(zip(COLUMNS, cells, strict=True))
    pitch = parse_int(num["pitch"], "pitch", where)
    start = parse_number(num["start"], "start", where)
    dur = parse_number(num["duration"], "duration", where)
    beat_type = parse_int(num["beat_type"], "beat_type", where)
    s_file = parse_int(num["string"], "string", where)
    p_file = parse_int(num["position"], "position", where)
    finger = parse_int(num["finger"], "finger", where)
    if dur <= 0:
        raise PieceError(f"{where}: duration must be > 0 beats, got {dur}")
    if beat_type not in BEAT_TYPES:
        raise PieceError(f"{where}: beat_type must be {BEAT_TYPES.start}..{BEAT_TYPES.stop - 1}, "
                         f"got {beat_type}")
    if s_file != UNKNOWN_STRING and s_file not in FILE_STRING_CODES:
        raise PieceError(f"{where}: string must be 0 (unknown) or 1..4 (G, D, A, E), got {s_file}")
    if not UNKNOWN_POSITION <= p_file <= POSITION_CLASSES:
        raise PieceError(f"{where}: position must be 0 (none) or 1..{POSITION_CLASSES}, got {p_file}")
    if not 0 <= finger <= FINGER_MAX:
        raise PieceError(f"{where}: finger must be 0..{FINGER_MAX}, got {finger}")
    check_pitch(pitch, 0, where)
    position = None if p_file == UNKNOWN_POSITION else p_file - 1
    if s_file == UNKNOWN_STRING:
        n_before = len(repairs)
        string, position, stop = check_fingering(pitch, None, position, finger, 0, where, repairs)
        if len(repairs) == n_before:
            repairs.append(f"{where}: string 0 (unknown) → string left to the planner")
    else:
        string, position, stop = check_fingering(pitch, FILE_STRING_CODES[s_file], position, finger, 0,
                                                 where, repairs, strict=strict)
    return start, Note(pitch=pitch, onset=0.0, duration=dur, string=string, position=position,
                       finger=stop, where=where)


def split_bars(rows: list[tuple[float, Note]]) -> list[int]:
    """Bar index (0-based) of each ``(start, note)`` row, in file order (rules in the module doc)."""
    bars: list[int] = []
    bar = 0
    chord: list[Note] = []
    prev_start: float | None = None
    for start, note in rows:
        if prev_start is not None:
            if start < prev_start - TIME_TOL_BEATS:
                bar += 1
                chord = []
            elif abs(start - prev_start) <= TIME_TOL_BEATS:
                if any(n.pitch == note.pitch or (n.string is not None and n.string == note.string)
                       or abs(n.duration - note.duration) > TIME_TOL_BEATS for n in chord):
                    bar += 1
                    chord = []
            else:
                chord = []
        chord.append(note)
        bars.append(bar)
        prev_start = start
    return bars


def read_tnua(path: Path, *, strict: bool = False) -> Piece:
    """One TNUA CSV → a :class:`Piece` (source ``"tnua"``, name = file stem, e.g. ``"vio3_bach2"``).

    Onsets/durations in beats (quarter notes), the first note at 0; notes
    sorted by onset; bow ``None``, ``slurred`` False on every note.
    ``meta``: ``piece`` ("bach2"), ``annotator`` (3), ``repairs`` (strings
    naming file and row), ``double_stops``, ``bars``, ``common_bar_beats``,
    ``bar_lengths`` (0-based bar index → beats), ``bar_length_counts``,
    ``meter_runs``, ``pickup_bar_beats``, ``total_beats``, ``rows``.
    ``strict``: raise :class:`PieceError` for a row whose annotated string
    cannot sound its pitch (below the open string, or an "open" note off the
    open pitch) instead of repairing it — most real files have such rows,
    so the default repairs.
    """
    path = Path(path)
    piece_name, annotator = _parse_name(path)
    repairs: list[str] = []
    rows = [_parse_row(path, line, cells, repairs, strict) for line, cells in read_table(path, COLUMNS)]
    bars = split_bars(rows)
    layout = infer_bar_lengths(bar_table((b, s, n) for b, (s, n) in zip(bars, rows, strict=True)))
    onsets = np.array([layout.starts[b] + s for b, (s, _) in zip(bars, rows, strict=True)])
    first = float(onsets.min())
    onsets -= first
    order = np.argsort(onsets, kind="stable")
    notes = [rows[k][1].copy(onset=float(onsets[k])) for k in order]
    trim_string_overlaps(notes, repairs)
    meta = {"file": str(path), "piece": piece_name, "annotator": annotator, "rows": len(rows),
            "repairs": repairs, "double_stops": count_double_stops(notes), "bars": bars[-1] + 1,
            "total_beats": max(n.end for n in notes), **bar_meta(layout, first)}
    return Piece(name=path.stem, source="tnua", notes=notes, meta=meta)
