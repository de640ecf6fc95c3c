"""Violin melodies from the score corpus shipped inside the music21 package (no network).

Three collections:

* Ryan's Mammoth Collection (``ryansMammoth/``, one fiddle tune per ABC file) and
  O'Neill's Music of Ireland, 1850 (``oneills1850/``, many tunes per ABC file;
  some files overlap, a tune number is listed once): each tune is a piece,
  identified as ``"<corpus path>#<ABC X: number>"``.
* The string quartets of Haydn, Mozart and Beethoven in the corpus: the first
  violin part of each file (a movement, or a whole quartet where the corpus
  has it in one file), identified as ``"<corpus path>#violin1"``.

:func:`list_music21` works from file names and the first lines of each file
(ABC tune numbers, the MusicXML part list) and parses nothing; parsing happens
in :func:`read_music21`, from the source file every time (music21's pickle
cache is bypassed: nothing is written to disk).

What a Piece from here holds: onsets and durations in quarter notes from the
first note; tied notes merged; grace notes dropped; rests kept as gaps; in a
measure with several voices only the first voice; chords as double stops of
at most two notes (the top two when a violin can play them together, else
the top note with the highest other note that it can, else the top note
alone); notes under a slur after its first note ``slurred=True``; up-bow and
down-bow marks as ``bow``; pizzicato (articulation, or the "pizz."/"arco"
text) as ``pizz``; a fingering mark 0–4 on a single note as ``finger``;
tempo from the first metronome mark with an explicit number, else None.
Pitches are moved into the violin's range by octaves: the whole piece when
one octave shift fits it, else single notes (at most
:data:`MAX_FOLDED_FRACTION` of them; more is a PieceError). Repeats are not
expanded. ``meta`` holds ``bar_onsets`` (bar starts in beats from the first
note, an incomplete first bar excluded: the planner's downbeats),
``time_signature``, ``title``, ``composer``, ``collection``, ``identifier``,
``transposed_st``, ``folded_notes``, ``dropped_chord_notes``, ``dropped_slurs``.
"""

from __future__ import annotations

import re
import zipfile
from fractions import Fraction
from functools import lru_cache
from pathlib import Path

import numpy as np

from models import labels as L

from ..planner import double_stop_playable
from ..score import Note, Piece, PieceError

# ---------------------------------------------------------------- constants ---
SOURCE = "music21"
# fiddle-tune collections → whether X: numbers are the book's tune numbers (files overlap: list each once)
FIDDLE_COLLECTIONS = {"ryansMammoth": False, "oneills1850": True}
QUARTET_COMPOSERS = ("haydn", "mozart", "beethoven")
SCORE_SUFFIXES = (".mxl", ".musicxml", ".xml", ".krn")  # preference order when one work has several
VIOLIN1 = "violin1"  # identifier tag of a quartet's first violin part
MIN_NOTES = 8  # shorter melodies are not worth a take
MAX_CHORD_KEEP = 2  # double stops at most
MAX_FOLDED_FRACTION = 0.1  # notes moved alone by octaves into range, as a fraction of all notes
OCTAVE_ST = 12
MAX_OCTAVE_SHIFT = 3  # whole-piece transposition tried up to ± this many octaves
PART_LIST_BYTES = 1 << 20  # the MusicXML part list lies in the file's first MiB
TIME_TOL_BEATS = 1e-6
MAX_SLUR_BEATS = 8.0  # longer slurs are parse artefacts (no bow lasts that long in these pieces)
_VIOLIN_RE = re.compile(r"viol(?:in|ino|ine)(?!a)|\bvl\b|\bvn\b", re.IGNORECASE)
_ABC_X_RE = re.compile(r"^X:\s*(\d+)", re.MULTILINE)


class Music21CorpusError(PieceError):
    """A corpus identifier that does not exist, or a score that cannot be read as a violin melody."""


def corpus_root() -> Path:
    """The folder of the corpus shipped inside the installed music21 package."""
    import music21  # heavy; imported only where the corpus is used

    return Path(music21.__file__).parent / "corpus"


# ------------------------------------------------------------------ listing ---
def _abc_numbers(path: Path) -> list[int]:
    """The ``X:`` tune numbers of an ABC file, in file order."""
    return [int(x) for x in _ABC_X_RE.findall(path.read_text(encoding="utf-8", errors="replace"))]


def _xml_part_names(path: Path) -> list[str] | None:
    """Part names from the part list at the top of a MusicXML file (zipped or not); None if unreadable."""
    try:
        if path.suffix == ".mxl":
            with zipfile.ZipFile(path) as z:
                inner = [n for n in z.namelist() if not n.startswith("META-INF") and n != "mimetype"]
                if not inner:
                    return None
                with z.open(inner[0]) as fh:
                    raw = fh.read(PART_LIST_BYTES)
        else:
            with open(path, "rb") as fh:
                raw = fh.read(PART_LIST_BYTES)
    except (OSError, zipfile.BadZipFile):
        return None
    if raw.startswith((b"\xff\xfe", b"\xfe\xff")):
        text = raw.decode("utf-16", errors="replace")
    else:
        text = raw.decode("utf-8", errors="replace")
    end = text.find("</part-list>")
    if end < 0:
        return None
    names = re.findall(r"<part-name[^>]*>([^<]*)</part-name>", text[:end])
    return [n.strip() for n in names]


def _krn_has_violin(path: Path) -> bool | None:
    """Humdrum: True when an instrument line names a violin; None when none is named."""
    head = path.read_text(encoding="utf-8", errors="replace")[:PART_LIST_BYTES]
    instruments = re.findall(r"\*I(?:\"|)([A-Za-z]+)", head)
    if not instruments:
        return None
    return any(i.lower().startswith(("violn", "violin")) for i in instruments)


def _has_violin(path: Path) -> bool:
    """Cheap check from the file's head; undecidable files are kept (read_music21 decides)."""
    if path.suffix == ".krn":
        found = _krn_has_violin(path)
        return True if found is None else found
    names = _xml_part_names(path)
    if names is None:
        return True
    return any(_VIOLIN_RE.search(n) for n in names)


@lru_cache(maxsize=1)
def _catalogue() -> tuple[str, ...]:
    """Every identifier the reader knows, sorted; built from file names and file heads."""
    root = corpus_root()
    out: list[str] = []
    for coll, book_numbers in FIDDLE_COLLECTIONS.items():
        seen: set[int] = set()
        for path in sorted((root / coll).glob("*.abc")):
            rel = path.relative_to(root).as_posix()
            for x in _abc_numbers(path):
                if book_numbers and x in seen:  # overlapping files repeat tune numbers
                    continue
                seen.add(x)
                out.append(f"{rel}#{x}")
    for composer in QUARTET_COMPOSERS:
        works: dict[str, Path] = {}
        for path in sorted((root / composer).rglob("*")):
            if path.suffix not in SCORE_SUFFIXES:
                continue
            stem = path.with_suffix("").relative_to(root).as_posix()
            best = works.get(stem)
            if best is None or SCORE_SUFFIXES.index(path.suffix) < SCORE_SUFFIXES.index(best.suffix):
                works[stem] = path
        for path in works.values():
            if _has_violin(path):
                out.append(f"{path.relative_to(root).as_posix()}#{VIOLIN1}")
    return tuple(sorted(out))


def list_music21(n: int, seed: int = 0) -> list[str]:
    """Up to ``n`` corpus identifiers, a seeded random draw from the sorted catalogue.

    Deterministic for a given installed music21 corpus, ``n`` and ``seed``; a larger
    ``n`` extends the list of a smaller one. Identifiers look like
    ``"oneills1850/0001-0050.abc#5"`` or ``"mozart/k80/movement1.mxl#violin1"``.
    Not every listed item is usable: :func:`read_music21` raises PieceError for
    those that are not (too short, unreadable).
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise Music21CorpusError(f"expected a count n >= 0, got {n!r}")
    cat = _catalogue()
    order = np.random.default_rng(seed).permutation(len(cat))
    return [cat[i] for i in order[: int(n)]]


# ------------------------------------------------------------------ reading ---
def _parse(identifier: str):
    """(music21 Score, part, collection) for an identifier of the catalogue."""
    from music21 import converter, stream
    from music21.exceptions21 import Music21Exception

    if not isinstance(identifier, str) or "#" not in identifier:
        raise Music21CorpusError(
            f"expected an identifier 'path#tune' or 'path#{VIOLIN1}', got {identifier!r}"
        )
    rel, tag = identifier.rsplit("#", 1)
    if identifier not in _catalogue():
        raise Music21CorpusError(f"{identifier}: not in the music21 corpus catalogue (see list_music21)")
    path = corpus_root() / rel
    collection = rel.split("/", 1)[0]
    try:
        if path.suffix == ".abc":
            parsed = converter.parse(path, number=int(tag), forceSource=True, storePickle=False)
        else:
            parsed = converter.parse(path, forceSource=True, storePickle=False)
    except (Music21Exception, ValueError, IndexError, KeyError, TypeError, ZeroDivisionError) as e:
        raise Music21CorpusError(f"{identifier}: music21 cannot parse it: {type(e).__name__}: {e}") from e
    if isinstance(parsed, stream.Opus):
        scores = list(parsed.scores)
        if not scores:
            raise Music21CorpusError(f"{identifier}: the file holds no score")
        parsed = scores[0]
    parts = list(parsed.parts) if isinstance(parsed, stream.Score) else [parsed]
    if not parts:
        raise Music21CorpusError(f"{identifier}: the score has no parts")
    if tag == VIOLIN1:
        violins = [p for p in parts if _VIOLIN_RE.search(_part_label(p))]
        if not violins:
            names = [_part_label(p) for p in parts]
            raise Music21CorpusError(f"{identifier}: expected a violin part, found parts {names}")
        part = violins[0]
    else:
        part = parts[0]
    return parsed, part, collection


def _part_label(part) -> str:
    inst = part.getInstrument(returnDefault=False)
    return " ".join(str(x) for x in (part.partName, inst.instrumentName if inst else None) if x)


def _slur_ranges(part) -> tuple[list[tuple[float, float]], int]:
    """(first, last) onsets in quarter notes of the part's slurs, before ties are merged.

    Slurs longer than :data:`MAX_SLUR_BEATS` are dropped (music21's ABC parser
    leaves a slur around a tuplet, ``((3abc)``, open to the end of the tune);
    returns the ranges and how many were dropped.
    """
    from music21 import spanner
    from music21.sites import SitesException

    out = []
    dropped = 0
    for sl in part.spannerBundle.getByClass(spanner.Slur):
        els = sl.getSpannedElements()
        if len(els) < 2:
            continue
        try:
            a = float(els[0].getOffsetInHierarchy(part))
            b = float(els[-1].getOffsetInHierarchy(part))
        except SitesException:  # an end point outside this part (a slur drawn across staves)
            continue
        if abs(b - a) > MAX_SLUR_BEATS:
            dropped += 1
            continue
        out.append((min(a, b), max(a, b)))
    return out, dropped


def _pizz_switches(part) -> list[tuple[float, bool]]:
    """(onset, pizzicato on?) from "pizz." / "arco" texts, sorted."""
    from music21 import expressions

    out = []
    for te in part.recurse().getElementsByClass(expressions.TextExpression):
        text = (te.content or "").strip().lower()
        if text.startswith("pizz"):
            out.append((float(te.getOffsetInHierarchy(part)), True))
        elif text.startswith("arco"):
            out.append((float(te.getOffsetInHierarchy(part)), False))
    return sorted(out)


def _melody_elements(part):
    """Yield (onset, element, measure number) of the first voice, in time order."""
    from music21 import stream

    measures = list(part.getElementsByClass(stream.Measure))
    if not measures:
        for el in part.flatten().notesAndRests:
            yield float(el.offset), el, None
        return
    for m in measures:
        m_off = float(m.offset)
        if m.hasVoices():
            v = m.voices[0]
            base, els = m_off + float(v.offset), v.notesAndRests
        else:
            base, els = m_off, m.notesAndRests
        for el in els:
            yield base + float(el.offset), el, m.number


def _bar_onsets(part) -> list[float]:
    """Downbeats in quarter notes from the part's start.

    A bar shorter than its time signature is a pickup (no downbeat) when a full
    bar follows it; two short bars in a row are a bar split by a repeat sign or
    a section's short last bar and the next section's pickup: the first starts
    on a downbeat, the second does not. A short last bar starts on a downbeat.
    """
    from music21 import stream

    measures = list(part.getElementsByClass(stream.Measure))
    short = [
        float(m.duration.quarterLength) < float(m.barDuration.quarterLength) - TIME_TOL_BEATS
        or m.paddingLeft > 0
        for m in measures
    ]
    out = []
    k = 0
    while k < len(measures):
        if not short[k] or k + 1 == len(measures):
            out.append(float(measures[k].offset))
        elif short[k + 1]:
            out.append(float(measures[k].offset))
            k += 1  # the second of the pair is no downbeat
        k += 1
    return out


def _chord_pitches(midis: list[int]) -> tuple[list[int], int]:
    """At most two pitches of a chord a violin can sound together; and how many were dropped."""
    ps = sorted(set(midis), reverse=True)
    if len(ps) == 1:
        return ps, len(midis) - 1
    top = ps[0]
    for other in ps[1:]:
        if double_stop_playable([top, other]):
            return [other, top], len(midis) - 2
    return [top], len(midis) - 1


def _fit_range(pitches: np.ndarray, identifier: str) -> tuple[np.ndarray, int, int]:
    """Move pitches into the violin's range by octaves: (pitches, whole-piece shift, notes folded)."""
    lo, hi = L.VIOLIN_LOWEST_MIDI, L.VIOLIN_HIGHEST_MIDI
    shifts = sorted(range(-MAX_OCTAVE_SHIFT, MAX_OCTAVE_SHIFT + 1), key=lambda k: (abs(k), -k))
    outside = [int(((pitches + k * OCTAVE_ST < lo) | (pitches + k * OCTAVE_ST > hi)).sum()) for k in shifts]
    k = shifts[int(np.argmin(outside))]
    out = pitches + k * OCTAVE_ST
    low, high = out < lo, out > hi
    folded = int((low | high).sum())
    if folded > MAX_FOLDED_FRACTION * len(out):
        raise Music21CorpusError(
            f"{identifier}: range {int(pitches.min())}..{int(pitches.max())} does not fit the violin's "
            f"{lo}..{hi}: {folded} of {len(out)} notes would have to move alone by octaves"
        )
    out = np.where(low, out + OCTAVE_ST * np.ceil((lo - out) / OCTAVE_ST), out)
    out = np.where(high, out - OCTAVE_ST * np.ceil((out - hi) / OCTAVE_ST), out)
    return out.astype(int), k * OCTAVE_ST, folded


def read_music21(identifier: str) -> Piece:
    """Parse one corpus item into a Piece (source "music21"), as the module docstring describes.

    Raises Music21CorpusError (a PieceError) for an unknown identifier, a score
    music21 cannot parse, a part with fewer than :data:`MIN_NOTES` notes, or a
    range that octave moves cannot fit.
    """
    from music21 import articulations, chord, note, tempo

    score, part, collection = _parse(identifier)
    slurs, dropped_slurs = _slur_ranges(part)
    pizz_switches = _pizz_switches(part)
    bars = _bar_onsets(part)
    mm = next(
        (m for m in part.recurse().getElementsByClass(tempo.MetronomeMark)
         if m.number is not None and not m.numberImplicit),
        None,
    )
    if mm is None and score is not part:
        mm = next(
            (m for m in score.recurse().getElementsByClass(tempo.MetronomeMark)
             if m.number is not None and not m.numberImplicit),
            None,
        )
    part.stripTies(inPlace=True)

    rows: list[dict] = []  # one per kept pitch
    dropped = 0
    for onset, el, bar in _melody_elements(part):
        if isinstance(el, note.Rest) or el.duration.isGrace or el.quarterLength <= 0:
            continue
        if isinstance(el, chord.Chord):
            midis = [p.midi for p in el.pitches]
            if not midis:
                continue
            keep, d = _chord_pitches(midis)
            dropped += d
        elif isinstance(el, note.Note):
            keep = [el.pitch.midi]
        else:  # unpitched percussion and the like
            continue
        bow = finger = None
        pizz = False
        for a in el.articulations:
            if isinstance(a, articulations.UpBow):
                bow = L.UP
            elif isinstance(a, articulations.DownBow):
                bow = L.DOWN
            elif isinstance(a, articulations.Pizzicato):
                pizz = True
            elif isinstance(a, articulations.Fingering) and len(keep) == 1:
                fn = a.fingerNumber
                if isinstance(fn, int) and 0 <= fn <= 4:
                    finger = fn
        on = [s for t, s in pizz_switches if t <= onset + TIME_TOL_BEATS]
        pizz = pizz or (bool(on) and on[-1])
        beat = Fraction(onset).limit_denominator(96)
        for p in keep:
            rows.append(
                dict(pitch=int(p), onset=float(onset), duration=float(el.quarterLength), bow=bow,
                     finger=finger, pizz=pizz, where=f"{identifier} bar {bar} beat {beat}")
            )
    if len(rows) < MIN_NOTES:
        raise Music21CorpusError(f"{identifier}: {len(rows)} notes, expected at least {MIN_NOTES}")

    rows.sort(key=lambda r: (r["onset"], r["pitch"]))
    onsets = np.array([r["onset"] for r in rows])
    # a monophonic line plus double stops: a note ends where the next onset begins
    nxt = np.append(onsets[1:], np.inf)
    for k in range(len(rows) - 2, -1, -1):
        if abs(nxt[k] - onsets[k]) < TIME_TOL_BEATS:
            nxt[k] = nxt[k + 1]
    pitches, shift, folded = _fit_range(np.array([r["pitch"] for r in rows]), identifier)
    slurred = np.zeros(len(rows), dtype=bool)
    for a, b in slurs:
        slurred |= (onsets > a + TIME_TOL_BEATS) & (onsets <= b + TIME_TOL_BEATS)
    t0 = float(onsets[0])
    notes: list[Note] = []
    for r, p, nx, sl in zip(rows, pitches, nxt, slurred, strict=True):
        on = r["onset"]
        if notes and abs(notes[-1].onset - (on - t0)) < TIME_TOL_BEATS and notes[-1].pitch == p:
            continue  # an octave fold made two chord notes one
        notes.append(
            Note(pitch=int(p), onset=on - t0, duration=min(r["duration"], nx - on), bow=r["bow"],
                 finger=r["finger"], pizz=r["pizz"], slurred=bool(sl), where=r["where"])
        )
    md = score.metadata
    ts = next(iter(part.recurse().getElementsByClass("TimeSignature")), None)
    meta = {
        "identifier": identifier,
        "collection": collection,
        "title": (md.title if md is not None else None) or identifier,
        "composer": md.composer if md is not None else None,
        "time_signature": ts.ratioString if ts is not None else None,
        "bar_onsets": [b - t0 for b in bars if b - t0 >= -TIME_TOL_BEATS],
        "transposed_st": shift,
        "folded_notes": folded,
        "dropped_chord_notes": dropped,
        "dropped_slurs": dropped_slurs,
    }
    tempo_bpm = float(mm.getQuarterBPM()) if mm is not None else None
    return Piece(name=identifier, source=SOURCE, notes=notes, tempo_bpm=tempo_bpm, meta=meta)
