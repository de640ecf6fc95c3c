"""Readers of the annotation data sets and of the authors' data layout (DESIGN.md §8).

- :func:`read_ytvf` / :func:`list_ytvf`: YTVF CSVs (bowing, string, position, finger) → :class:`Piece`;
- :func:`read_tnua` / :func:`list_tnua` / :func:`tnua_piece_groups`: TNUA CSVs (string, position,
  finger; ten violinists per piece) → :class:`Piece`;
- :func:`read_authors` / :func:`list_authors` / :func:`iter_authors`: the SyncViolinist authors'
  joblib layout → :class:`AuthorsItem` (mel, joints, (T, 4) labels, audio).

Malformed annotation files raise :class:`~offline_train.dataset.score.PieceError`; a broken
authors' layout raises :class:`AuthorsLayoutError`.
"""

from .authors import AuthorsItem, AuthorsLayoutError, iter_authors, list_authors, read_authors
from .tnua import list_tnua, read_tnua, tnua_piece_groups
from .ytvf import list_ytvf, read_ytvf

__all__ = [
    "AuthorsItem",
    "AuthorsLayoutError",
    "iter_authors",
    "list_authors",
    "list_tnua",
    "list_ytvf",
    "read_authors",
    "read_tnua",
    "read_ytvf",
    "tnua_piece_groups",
]
