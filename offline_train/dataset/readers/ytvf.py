"""YTVF annotations (DESIGN.md §8): note-by-note bowing, string, position, finger.

One CSV per piece, one row per note, columns
``pitch,bars,start,duration,string,position,finger,bowing,harmonic``
(``../shared/data/ytvf/COLUMNS.md``). ``start`` is in beats (quarter notes)
within bar ``bars``; there is no meter column, so bar lengths are inferred
from the notes (:func:`infer_bar_lengths`). The reader returns a
:class:`~offline_train.dataset.score.Piece` whose onsets are absolute beats from the
first note.

Quirks of the real files, each repaired and recorded as a string naming the
file and row in ``piece.meta["repairs"]``:

- a note tied over a barline carries the number of the bar it ends in while
  its ``start`` counts in the bar it begins in (rows then run backwards in
  time); it is moved back one bar;
- bowing 0 and 11 (undocumented) → bow ``None`` (the planner decides);
- position above 12 (14 occurs) → the 12th-position class;
- harmonic 3 (undocumented) → artificial harmonic;
- a string that cannot sound the pitch with the annotated position and finger
  (below the open string, an "open" note that is not the open pitch, or a
  stop a string away from the pitch): the one string on which that position
  and finger give the pitch, else string/position/finger ``None``.

Malformed rows raise :class:`~offline_train.dataset.score.PieceError` with the file
and the 1-based row number (header = row 1).

The table reading, pitch and fingering checks and bar-length inference here
are shared with the TNUA reader (:mod:`offline_train.dataset.readers.tnua`).
"""

from __future__ import annotations

import csv
import math
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from models import labels as L

from ..score import Note, Piece, PieceError

# ----------------------------------------------------------------------------- constants
COLUMNS = ("pitch", "bars", "start", "duration", "string", "position", "finger", "bowing", "harmonic")

FILE_STRING_CODES = {1: L.G, 2: L.D, 3: L.A, 4: L.E}  # the files' 1..4 = G, D, A, E → our codes
STRING_NAMES = {L.E: "E", L.A: "A", L.D: "D", L.G: "G"}
BOWING_CODES = {1: L.DOWN, 2: L.UP}
PIZZ_BOWING = {3: "right-hand pizz", 4: "left-hand pizz"}
UNDOCUMENTED_BOWING = (0, 11)  # seen in the real files: bow left to the planner
HARMONIC_CODES = {0: 0, 1: 1, 2: 2}  # empty cell = 0 = none; 1 natural, 2 artificial
UNDOCUMENTED_HARMONIC = {3: 2}  # seen in the real files: read as artificial
POSITION_FIRST, POSITION_CLASSES = 1, L.N_POSITIONS  # files count positions 1..12
POSITION_ANNOTATED_MAX = 16  # positions 13..16 exist on the fingerboard: clamped to the 12th class
FINGER_MAX = 4

TIME_TOL_BEATS = 1.0 / 32.0  # beats; onset/duration comparisons (the files round tuplets, some jitter)
METER_GRID_BEATS = 0.5  # beats; bar lengths are multiples of an eighth note (1 beat for x/4 pieces)
METER_RUN_MIN_BARS = 8  # consecutive full bars needed to accept bars shorter than the common one
SECTION_MIN_BARS = 4  # bars needing a longer meter before the bars around them take it too
STANDARD_METERS_BEATS = (1.5, 2.0, 3.0, 4.0, 4.5, 6.0, 9.0, 12.0)  # 3/8 2/4 3/4 4/4 9/8 6/4 9/4 12/4

HARMONIC_SPAN_SEMITONES = 24  # an artificial harmonic sounds up to two octaves above the stop
DIATONIC_STEP_SEMITONES = 12.0 / 7.0  # mean scale step; position p finger f ≈ p + f - 1 steps up
FINGERING_TOL_SEMITONES = 2.5  # |pitch - expected stop| within this: position/finger fit the string
STRING_SLIP_SEMITONES = 5.0  # a stop this far from the pitch names the wrong string


# ----------------------------------------------------------------------------- shared helpers
def read_table(path: Path, columns: tuple[str, ...]) -> list[tuple[int, list[str]]]:
    """Rows of a headed CSV as ``(row number, cells)``; the header is row 1.

    Checks the header against ``columns`` and every row's cell count; skips
    blank lines. Raises :class:`PieceError` for a missing/unreadable file, a
    wrong header, a wrong cell count, or a file without any note row.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as e:
        raise PieceError(f"{path}: cannot read ({e})") from e
    reader = csv.reader(text.splitlines())
    rows: list[tuple[int, list[str]]] = []
    header: list[str] | None = None
    for cells in reader:
        if not any(c.strip() for c in cells):
            continue
        if header is None:
            header = [c.strip().lower() for c in cells]
            if tuple(header) != columns:
                raise PieceError(f"{path} row {reader.line_num}: expected the header {','.join(columns)}, "
                                 f"got {','.join(header)}")
            continue
        if len(cells) != len(columns):
            raise PieceError(f"{path} row {reader.line_num}: expected {len(columns)} columns "
                             f"({','.join(columns)}), got {len(cells)}")
        rows.append((reader.line_num, [c.strip() for c in cells]))
    if not rows:
        raise PieceError(f"{path} has no notes")
    return rows


def parse_number(cell: str, column: str, where: str) -> float:
    """One numeric cell (beats, ...); a blank or non-numeric cell raises :class:`PieceError`."""
    try:
        v = float(cell)
    except ValueError:
        raise PieceError(f"{where}: {column} must be a number, got {cell!r}") from None
    if not math.isfinite(v):
        raise PieceError(f"{where}: {column} must be finite, got {cell!r}")
    return v


def parse_int(cell: str, column: str, where: str, *, empty: int | None = None) -> int:
    """One whole-number cell (codes, MIDI pitch); ``empty`` is the value of a blank cell (None: an error)."""
    if cell == "" and empty is not None:
        return empty
    v = parse_number(cell, column, where)
    if v != int(v):
        raise PieceError(f"{where}: {column} must be a whole number, got {cell!r}")
    return int(v)


def check_pitch(pitch: int, harmonic: int, where: str) -> None:
    """Raise unless the MIDI pitch is playable on a violin (harmonics may sound higher)."""
    top = L.VIOLIN_HIGHEST_MIDI + (HARMONIC_SPAN_SEMITONES if harmonic else 0)
    if not L.VIOLIN_LOWEST_MIDI <= pitch <= top:
        raise PieceError(f"{where}: pitch {pitch} is outside the violin range "
                         f"{L.VIOLIN_LOWEST_MIDI}..{top}{' for a harmonic' if harmonic else ''}")


def stop_offset(position: int, finger: int) -> float:
    """Semitones above the open string of ``finger`` (0 open, 1..4) in ``position`` (code 0 = 1st)."""
    return 0.0 if finger == L.OPEN else DIATONIC_STEP_SEMITONES * (position + finger)


def _fits(pitch: int, string: int, position: int | None, finger: int | None) -> bool:
    open_pitch = L.OPEN_STRING_MIDI[string]
    if pitch < open_pitch:
        return False
    if finger == L.OPEN:
        return pitch == open_pitch
    if finger is None or position is None:
        return True  # nothing to compare the stop with
    return abs(pitch - open_pitch - stop_offset(position, finger)) <= FINGERING_TOL_SEMITONES


def check_fingering(pitch: int, string: int | None, position: int | None, finger: int | None,
                    harmonic: int, where: str, repairs: list[str], *, strict: bool = False,
                    ) -> tuple[int | None, int | None, int | None]:
    """Make (string, position, finger) agree with the pitch; returns the codes to use.

    Codes are §4's (string E=0..G=3, position 0 = 1st, finger 0 = open);
    ``None`` = not annotated. The stop model: finger ``f`` in position ``p``
    lies ``p + f - 1`` mean scale steps (12/7 semitones) above the open string.

    - agrees (or nothing to compare): unchanged;
    - the string cannot sound the pitch (below its open pitch, or "open" but
      not the open pitch): with ``strict`` a :class:`PieceError`; else, when
      exactly one string fits the position and finger, that string, and when
      none fits, all three ``None`` (the planner decides) — both recorded;
    - the stop is a string away from the pitch and exactly one string fits:
      that string, recorded;
    - otherwise (playable, the stop a little off): unchanged.
    Harmonics (sounding pitch ≠ stop) are checked against the open pitch only.
    """
    if string is None:
        if harmonic or finger is None or (position is None and finger != L.OPEN):
            return string, position, finger
        fits = [s for s in STRING_NAMES if _fits(pitch, s, position, finger)]
        if len(fits) == 1:
            repairs.append(f"{where}: string unknown; {STRING_NAMES[fits[0]]} from pitch {pitch}, "
                           f"position {_pos_name(position)}, finger {finger}")
            return fits[0], position, finger
        return string, position, finger
    open_pitch = L.OPEN_STRING_MIDI[string]
    if harmonic:
        if pitch >= open_pitch:
            return string, position, finger
        impossible, slipped = True, False
    else:
        if _fits(pitch, string, position, finger):
            return string, position, finger
        impossible = pitch < open_pitch or finger == L.OPEN
        slipped = (finger is not None and position is not None and finger != L.OPEN
                   and abs(pitch - open_pitch - stop_offset(position, finger)) >= STRING_SLIP_SEMITONES)
    what = (f"pitch {pitch} on the {STRING_NAMES[string]} string with position {_pos_name(position)} "
            f"finger {finger}")
    if impossible and strict:
        raise PieceError(f"{where}: {what} cannot be played (open string {open_pitch})")
    fits = [] if harmonic else [s for s in STRING_NAMES if s != string and _fits(pitch, s, position, finger)]
    if len(fits) == 1 and (impossible or slipped):
        repairs.append(f"{where}: {what} → {STRING_NAMES[fits[0]]} string")
        return fits[0], position, finger
    if impossible:
        repairs.append(f"{where}: {what} cannot be played → string, position, finger left to the planner")
        return None, None, None
    return string, position, finger


def _pos_name(position: int | None) -> str:
    return "?" if position is None else str(position + POSITION_FIRST)


BarArrays = tuple[np.ndarray, np.ndarray, np.ndarray]  # starts (beats in bar), ends (beats), string codes


@dataclass
class BarLayout:
    """Inferred bar lengths. Beats are quarter notes; bars are the files' numbers (or 0-based indices)."""

    lengths: dict[int, float]  # every bar from the first to the last, missing ones included
    starts: dict[int, float]  # beat of each downbeat, the first bar's downbeat = 0
    common: float  # the piece's most common bar length
    grid: float  # bar lengths are multiples of this (beats)
    pickup: float | None = None  # length of a short first bar, when there is one
    meter_runs: list[tuple[int, int, float]] = field(default_factory=list)  # (first, last bar, beats)


def _round_up(x: float, grid: float) -> float:
    return math.ceil((x - TIME_TOL_BEATS) / grid) * grid


def _above(x: float, grid: float) -> float:
    return (math.floor((x + TIME_TOL_BEATS) / grid) + 1) * grid


def _mode(values: Iterable[float]) -> float | None:
    c = Counter(values)
    if not c:
        return None
    top = max(c.values())
    return max(v for v, n in c.items() if n == top)  # ties: the longer (short fills are often rests)


def _tie_room_needed(bar: dict, nxt: dict, between: float, length: float, grid: float) -> float:
    """Shortest bar length at which no note of ``bar`` still sounds at the next onset on its string.

    ``between``: beats of missing bars before ``nxt``; notes ending within ``length`` need nothing.
    """
    need = 0.0
    for end, string in zip(bar["ends"], bar["strings"], strict=True):
        if end <= length + TIME_TOL_BEATS:
            continue
        same = (nxt["strings"] == string) | (nxt["strings"] < 0) | (string < 0)
        if same.any():
            need = max(need, _round_up(float(end) - between - float(nxt["starts"][same].min()), grid))
    return need


def _meter_at_least(beats: float, grid: float) -> float:
    for m in STANDARD_METERS_BEATS:
        if m >= beats - TIME_TOL_BEATS:
            return m
    return _round_up(beats, grid)


def infer_bar_lengths(bars: Mapping[int, BarArrays]) -> BarLayout:
    """Bar lengths (beats) from the notes in each bar.

    ``bars`` maps a bar number to ``(starts, ends, strings)`` of the notes
    that begin in it: float arrays of beats within the bar (from its
    downbeat) and an int array of string codes (-1 = unknown). Rules:

    1. the common length C is the most frequent length of *full* bars — bars
       that start on the downbeat, are filled without a gap by ≥ 2 onsets and
       are followed by a bar that starts on its downbeat — measured to the end
       of the notes that start last (a note held from earlier may ring on) and
       rounded up to the eighth-note grid (ties: the longer); the grid is 1
       beat when C is whole;
    2. a bar *needs* more than C when a note starts at or after C, or when a
       note would otherwise still sound when the next bar's first note on the
       same string begins (a note tied over the barline may end in the next
       bar up to that onset; a note held on another string may overlap; a
       missing bar in between counts C beats);
    3. full bars of exactly C are C long and cut the piece into sections. A
       standard meter (:data:`STANDARD_METERS_BEATS`) longer than C that at
       least :data:`SECTION_MIN_BARS` bars of a section need exactly is the
       section's meter, and every bar of the section that needs no more gets
       it (a 4/4 passage in a 3/4 piece keeps its half-note bars 4 beats long);
       other bars get C, or the shortest standard meter that holds them;
    4. shorter than C only for a real meter change — a run of at least
       :data:`METER_RUN_MIN_BARS` consecutive full bars that end exactly on the
       same shorter length — or for a short first bar (a pickup written from
       beat 0) that is filled without a gap and followed by a downbeat;
    5. a bar number without notes (a full-bar rest, or a bar held through by a
       tied note) counts as a bar without evidence.
    """
    if not bars:
        raise PieceError("no bars to measure")
    nums = sorted(bars)
    st: dict[int, dict] = {}
    for b in nums:
        starts, ends = (np.asarray(a, dtype=np.float64) for a in bars[b][:2])
        order = np.argsort(starts, kind="stable")
        s, e, strings = starts[order], ends[order], np.asarray(bars[b][2], dtype=np.int64)[order]
        reach = np.maximum.accumulate(e)
        gaps = s[1:] > reach[:-1] + TIME_TOL_BEATS
        st[b] = {
            "first": float(s[0]), "onset_max": float(s[-1]), "end_max": float(reach[-1]),
            "last_end": float(e[s >= s[-1] - TIME_TOL_BEATS].max()),  # end of the notes that start last
            "n_onsets": len(np.unique(np.round(s / TIME_TOL_BEATS))),
            "contiguous": not bool(gaps.any()),
            "downbeat": abs(float(s[0])) <= TIME_TOL_BEATS,
            "starts": s, "ends": e, "strings": strings,
        }

    def full(b: int) -> bool:
        x = st[b]
        return (x["downbeat"] and x["contiguous"] and x["n_onsets"] >= 2
                and b + 1 in st and st[b + 1]["downbeat"])

    mode = _mode(_round_up(st[b]["last_end"], METER_GRID_BEATS) for b in nums if full(b))
    if mode is None:
        mode = _mode(_round_up(st[b]["end_max"], METER_GRID_BEATS) for b in nums)
    common = max(float(mode if mode is not None else METER_GRID_BEATS), METER_GRID_BEATS)
    grid = 1.0 if common.is_integer() else METER_GRID_BEATS
    layout = BarLayout({}, {}, common, grid)

    # per bar: the length its notes need (0 for a missing bar), and whether it is a full bar of exactly C
    following = dict(zip(nums, nums[1:], strict=False))
    seq = list(range(nums[0], nums[-1] + 1))
    need: dict[int, float] = {}
    exact_common: dict[int, bool] = {}
    for b in seq:
        x = st.get(b)
        if x is None:
            need[b], exact_common[b] = 0.0, False
            continue
        n = _above(x["onset_max"], grid)
        nb = following.get(b)
        if nb is not None:
            n = max(n, _tie_room_needed(x, st[nb], common * (nb - b - 1), common, grid))
        need[b] = n
        exact_common[b] = full(b) and abs(x["last_end"] - common) <= TIME_TOL_BEATS and n <= common
    # sections: runs of bars between full bars of exactly C; a meter needed by enough of a section's bars
    # (exactly) is that section's meter
    lengths = layout.lengths
    section: list[int] = []
    with_end: list[int | None] = [*seq, None]  # None closes the last section
    for cur in with_end:
        if cur is not None and not exact_common[cur]:
            section.append(cur)
            continue
        counts = Counter(need[c] for c in section if need[c] > common + TIME_TOL_BEATS
                         and need[c] in STANDARD_METERS_BEATS)
        meters = [m for m, k in counts.items() if k >= SECTION_MIN_BARS]
        meter = max(meters) if meters else common
        for c in section:
            lengths[c] = meter if need[c] <= meter + TIME_TOL_BEATS else _meter_at_least(need[c], grid)
        if cur is not None:
            lengths[cur] = common
        section = []

    def ends_on_grid(b: int) -> float | None:
        x = st[b]
        f = _round_up(x["end_max"], grid)
        exact = abs(x["end_max"] - f) <= TIME_TOL_BEATS and abs(x["last_end"] - f) <= TIME_TOL_BEATS
        return f if exact and f < common and x["onset_max"] < f else None

    run: list[int] = []
    present_end: list[int | None] = [*nums, None]  # None closes the last run
    for cur in present_end:
        f = ends_on_grid(cur) if cur is not None and full(cur) else None
        if f is not None and run and cur == run[-1] + 1 and ends_on_grid(run[-1]) == f:
            run.append(cur)
            continue
        short = ends_on_grid(run[0]) if run else None
        if short is not None and len(run) >= METER_RUN_MIN_BARS:
            for r in run:
                lengths[r] = short
            layout.meter_runs.append((run[0], run[-1], short))
        run = [cur] if cur is not None and f is not None else []
    b0 = nums[0]
    x0 = st[b0]
    pickup = ends_on_grid(b0)
    if (pickup is not None and x0["downbeat"] and x0["contiguous"] and b0 + 1 in st
            and st[b0 + 1]["downbeat"] and lengths[b0] >= common):
        lengths[b0] = layout.pickup = pickup
    t = 0.0
    for b in range(nums[0], nums[-1] + 1):
        layout.starts[b] = t
        t += lengths[b]
    return layout


def bar_table(items: Iterable[tuple[int, float, Note]]) -> dict[int, BarArrays]:
    """``(bar, start in bar, note)`` → the per-bar arrays :func:`infer_bar_lengths` takes.

    A note's end is cut at the next onset on its string in the same bar (one
    string sounds one note), as :func:`trim_string_overlaps` will cut it.
    """
    cols: dict[int, tuple[list[float], list[float], list[int]]] = {}
    for bar, start, note in items:
        s, e, k = cols.setdefault(bar, ([], [], []))
        s.append(start)
        e.append(start + note.duration)
        k.append(-1 if note.string is None else note.string)
    out = {}
    for b, (s, e, k) in cols.items():
        starts, ends, strings = np.array(s), np.array(e), np.array(k, dtype=np.int64)
        for i in range(len(starts)):
            later = (strings == strings[i]) & (strings[i] >= 0) & (starts > starts[i] + TIME_TOL_BEATS)
            if later.any():
                ends[i] = min(ends[i], starts[later].min())
        out[b] = (starts, ends, strings)
    return out


def trim_string_overlaps(notes: list[Note], repairs: list[str]) -> None:
    """Cut a note that still sounds when the next note on its string begins; ``notes`` sorted by onset.

    One string sounds one note: a longer written value (a voice held in the
    notation, a mistyped duration) ends at that onset. Notes on an unknown
    string and notes sharing an onset are left alone.
    """
    last: dict[int, Note] = {}
    for n in notes:
        if n.string is None:
            continue
        p = last.get(n.string)
        if p is not None and n.onset > p.onset + TIME_TOL_BEATS and p.end > n.onset + TIME_TOL_BEATS:
            repairs.append(f"{p.where}: {p.duration:g} beats sound into the next note on the "
                           f"{STRING_NAMES[n.string]} string ({n.where}) → {n.onset - p.onset:g} beats")
            p.duration = n.onset - p.onset
        last[n.string] = n


def bar_meta(layout: BarLayout, first_onset: float) -> dict:
    """The bar-length summary put into ``piece.meta``.

    ``bar_onsets``: the start of every bar in beats from the first note (the
    planner's downbeats); a pickup bar, which starts before the first note, is left out.
    """
    onsets = sorted(float(s - first_onset) for s in layout.starts.values()
                    if s - first_onset > -TIME_TOL_BEATS)
    return {
        "bar_onsets": [max(0.0, b) for b in onsets],
        "common_bar_beats": layout.common,
        "bar_lengths": dict(layout.lengths),
        "bar_length_counts": dict(sorted(Counter(layout.lengths.values()).items())),
        "meter_runs": list(layout.meter_runs),
        "pickup_bar_beats": layout.pickup,
    }


def count_double_stops(notes: list[Note]) -> int:
    """Onsets shared by two or more notes."""
    c = Counter(n.onset for n in notes)
    return sum(1 for k in c.values() if k > 1)


# ----------------------------------------------------------------------------- YTVF
@dataclass
class _Row:
    line: int
    bar: int
    start: float
    note: Note


def list_ytvf(directory: Path) -> list[Path]:
    """The YTVF CSV files of ``directory``, sorted by name (COLUMNS.md and other files left out)."""
    d = Path(directory)
    if not d.is_dir():
        raise FileNotFoundError(f"expected a directory of YTVF .csv files, got {d}")
    return sorted(p for p in d.iterdir() if p.suffix.lower() == ".csv" and p.is_file())


def _parse_row(path: Path, line: int, cells: list[str], repairs: list[str], strict: bool) -> _Row:
    where = f"{path.name} row {line}"
    num = {c: cells[i] for i, c in enumerate(COLUMNS)}
    pitch = parse_int(num["pitch"], "pitch", where)
    bar = parse_int(num["bars"], "bars", where)
    start = parse_number(num["start"], "start", where)
    dur = parse_number(num["duration"], "duration", where)
    s_file = parse_int(num["string"], "string", where)
    p_file = parse_int(num["position"], "position", where)
    finger = parse_int(num["finger"], "finger", where)
    bowing = parse_int(num["bowing"], "bowing", where)
    h_file = parse_int(num["harmonic"], "harmonic", where, empty=0)
    if bar < 0:
        raise PieceError(f"{where}: bars must be ≥ 0, got {bar}")
    if start < 0:
        raise PieceError(f"{where}: start must be ≥ 0 beats within the bar, got {start}")
    if dur <= 0:
        raise PieceError(f"{where}: duration must be > 0 beats, got {dur}")
    if s_file not in FILE_STRING_CODES:
        raise PieceError(f"{where}: string must be 1..4 (G, D, A, E), got {s_file}")
    if not POSITION_FIRST <= p_file <= POSITION_ANNOTATED_MAX:
        raise PieceError(f"{where}: position must be {POSITION_FIRST}..{POSITION_CLASSES}, got {p_file}")
    if not 0 <= finger <= FINGER_MAX:
        raise PieceError(f"{where}: finger must be 0..{FINGER_MAX}, got {finger}")
    if h_file in HARMONIC_CODES:
        harmonic = HARMONIC_CODES[h_file]
    elif h_file in UNDOCUMENTED_HARMONIC:
        harmonic = UNDOCUMENTED_HARMONIC[h_file]
        repairs.append(f"{where}: harmonic {h_file} (undocumented) → artificial harmonic")
    else:
        raise PieceError(f"{where}: harmonic must be empty, 1 (natural) or 2 (artificial), got {h_file}")
    bow, pizz = None, False
    if bowing in BOWING_CODES:
        bow = BOWING_CODES[bowing]
    elif bowing in PIZZ_BOWING:
        pizz = True
    elif bowing in UNDOCUMENTED_BOWING:
        repairs.append(f"{where}: bowing {bowing} (undocumented) → bow left to the planner")
    else:
        raise PieceError(f"{where}: bowing must be 1 (down), 2 (up), 3 or 4 (pizz), got {bowing}")
    position: int | None = p_file - POSITION_FIRST
    if p_file > POSITION_CLASSES:
        position = POSITION_CLASSES - 1
        repairs.append(f"{where}: position {p_file} is above the {POSITION_CLASSES}th → {POSITION_CLASSES}th")
    check_pitch(pitch, harmonic, where)
    string, position, stop = check_fingering(pitch, FILE_STRING_CODES[s_file], position, finger, harmonic,
                                             where, repairs, strict=strict)
    note = Note(pitch=pitch, onset=0.0, duration=dur, string=string, position=position, finger=stop,
                bow=bow, pizz=pizz, harmonic=harmonic, where=where)
    return _Row(line, bar, start, note)


def _fix_tied_bar_numbers(path: Path, rows: list[_Row], repairs: list[str]) -> None:
    """Move a chord that runs backwards in time against the next one back one bar (see module doc)."""
    events: list[list[_Row]] = []
    for r in rows:
        if events and (events[-1][0].bar, events[-1][0].start) == (r.bar, r.start):
            events[-1].append(r)
        else:
            events.append([r])
    for k in range(len(events) - 1):
        ev, nxt = events[k], events[k + 1]
        b, s = ev[0].bar, ev[0].start
        if nxt[0].bar == b and nxt[0].start < s - TIME_TOL_BEATS and b > 0:
            prev = events[k - 1][0] if k else None
            if prev is None or (prev.bar, prev.start) <= (b - 1, s):
                for r in ev:
                    r.bar = b - 1
                rows_txt = ", ".join(str(r.line) for r in ev)
                repairs.append(f"{path.name} row {rows_txt}: bar {b} beat {s:g} lies after bar {b} beat "
                               f"{nxt[0].start:g} (row {nxt[0].line}): a note tied over the barline "
                               f"→ bar {b - 1}")
    for a, c in zip(rows, rows[1:], strict=False):
        if (c.bar, c.start) < (a.bar, a.start - TIME_TOL_BEATS):
            raise PieceError(f"{path} row {c.line}: bar {c.bar} beat {c.start:g} comes before the previous "
                             f"row (bar {a.bar} beat {a.start:g}); expected rows in time order")


def mark_slurs(notes: list[Note]) -> None:
    """Set ``slurred`` on each note that continues the previous one in the same bow without a gap.

    ``notes`` sorted by onset; the notes of a chord share the stroke. A note
    after a rest (gap > :data:`TIME_TOL_BEATS`), after a pizzicato, or with a
    bow that is not annotated is a new stroke.
    """
    prev_bow: int | None = None
    prev_end = -math.inf
    i = 0
    while i < len(notes):
        j = i
        while j < len(notes) and notes[j].onset == notes[i].onset:
            j += 1
        chord = notes[i:j]
        bows = {n.bow for n in chord}
        bow = bows.pop() if len(bows) == 1 and not any(n.pizz for n in chord) else None
        slur = bow is not None and bow == prev_bow and chord[0].onset <= prev_end + TIME_TOL_BEATS
        for n in chord:
            n.slurred = slur
        prev_bow, prev_end = bow, max(n.end for n in chord)
        i = j


def read_ytvf(path: Path, *, strict: bool = False) -> Piece:
    """One YTVF CSV → a :class:`Piece` (source ``"ytvf"``, name = file stem).

    Onsets/durations in beats (quarter notes), the first note at 0; notes
    sorted by onset (a double stop: several notes on one onset, file order).
    ``meta``: ``repairs`` (strings naming file and row), ``double_stops``,
    ``common_bar_beats``, ``bar_lengths`` (bar number → beats, missing bars
    included), ``bar_length_counts``, ``meter_runs``, ``pickup_bar_beats``,
    ``total_beats``, ``rows``. ``strict``: raise :class:`PieceError` for a
    row whose annotated string cannot sound its pitch (below the open
    string, or an "open" note off the open pitch) instead of repairing it —
    the real files have such rows, so the default repairs.
    """
    path = Path(path)
    repairs: list[str] = []
    rows = [_parse_row(path, line, cells, repairs, strict) for line, cells in read_table(path, COLUMNS)]
    _fix_tied_bar_numbers(path, rows, repairs)
    layout = infer_bar_lengths(bar_table([(r.bar, r.start, r.note) for r in rows]))
    onsets = np.array([layout.starts[r.bar] + r.start for r in rows])
    first = float(onsets.min())
    onsets -= first
    order = np.argsort(onsets, kind="stable")
    notes = [rows[k].note.copy(onset=float(onsets[k])) for k in order]
    trim_string_overlaps(notes, repairs)
    mark_slurs(notes)
    meta = {"file": str(path), "rows": len(rows), "repairs": repairs,
            "double_stops": count_double_stops(notes), "total_beats": max(n.end for n in notes),
            **bar_meta(layout, first)}
    return Piece(name=path.stem, source="ytvf", notes=notes, meta=meta)
