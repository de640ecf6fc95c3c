"""The two data types the training-data path passes along.

``Piece``: notes in beats, as a reader (YTVF, TNUA, music21) or the planner
gives them. ``Performance``: the same notes played — in seconds, with every
playing parameter decided (string, position, finger, bow stroke, dynamics).
Renderers turn a Performance into audio, the procedural violinist into
joints, :func:`offline_train.dataset.performance.frame_labels` into (T, 4) codes.

Codes are those of :mod:`models.labels` (string E=0 … G=3, position 0 = 1st,
finger 0 = open, bow UP=0 / DOWN=1).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from models import labels as L


class PieceError(ValueError):
    """A piece or a row that cannot be used; the message names file and row."""


@dataclass
class Note:
    """One written note. Beats are quarter notes, from the piece's first note."""

    pitch: int  # MIDI, sounding pitch
    onset: float  # beats
    duration: float  # beats
    string: int | None = None  # 0..3 (E, A, D, G); None: the planner decides
    position: int | None = None  # 0..11 (1st .. 12th)
    finger: int | None = None  # 0..4 (open, index .. pinky)
    bow: int | None = None  # L.UP / L.DOWN; None: the planner decides
    pizz: bool = False
    harmonic: int = 0  # 0 none, 1 natural, 2 artificial
    slurred: bool = False  # played in the same bow as the previous note (a slur/legato marking)
    where: str = ""  # "file.csv row 12", for messages

    @property
    def end(self) -> float:
        return self.onset + self.duration

    def copy(self, **changes) -> Note:
        return replace(self, **changes)


@dataclass
class Piece:
    """A note list with its provenance; notes sorted by onset (chords share an onset)."""

    name: str
    source: str  # "ytvf" | "tnua" | "music21" | …
    notes: list[Note]
    tempo_bpm: float | None = None  # quarter notes per minute, if the source suggests one
    meta: dict = field(default_factory=dict)

    def complete(self) -> bool:
        """True when every note has string, position, finger and (unless pizz) bow."""
        return all(
            n.string is not None and n.position is not None and n.finger is not None
            and (n.bow is not None or n.pizz)
            for n in self.notes
        )


@dataclass
class PlayedNote:
    """A note as played; times in seconds from the start of the audio."""

    pitch: int
    start: float  # s, onset
    end: float  # s, release (after the articulation gap)
    string: int
    position: int
    finger: int
    bow: int | None  # L.UP / L.DOWN; None for pizzicato
    velocity: float = 0.7  # dynamics 0..1 (pp ≈ 0.25, ff ≈ 1)
    new_stroke: bool = True  # bow changes direction or re-attacks here; False: slurred
    pizz: bool = False
    harmonic: int = 0
    chord: int = 0  # notes of one double stop share a chord id (> 0)
    vibrato_rate: float = 0.0  # Hz (5-7 on long notes, 0 = none); audio and motion both follow it
    vibrato_depth: float = 0.0  # semitones, peak deviation (0.1-0.5)
    vibrato_onset: float = 0.15  # s after start before vibrato begins

    @property
    def duration(self) -> float:
        return self.end - self.start


@dataclass
class Performance:
    """A rendered interpretation of a Piece."""

    name: str
    source: str
    notes: list[PlayedNote]  # sorted by start
    duration: float  # s, total audio length (includes lead-in and tail)
    tempo_bpm: float
    seed: int = 0
    meta: dict = field(default_factory=dict)

    def check(self) -> None:
        """Raise PieceError if a code is outside §4 or times run backwards."""
        for i, n in enumerate(self.notes):
            if not (0 <= n.string < 4 and 0 <= n.position < L.N_POSITIONS and 0 <= n.finger < 5):
                raise PieceError(f"{self.name}: played note {i} has codes out of range: {n}")
            if not n.end > n.start >= 0:
                raise PieceError(f"{self.name}: played note {i} has start {n.start}, end {n.end}")
            if n.bow is None and not n.pizz:
                raise PieceError(f"{self.name}: played note {i} is bowed but has no bow direction")
