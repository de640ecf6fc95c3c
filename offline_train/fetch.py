"""Fetch the public data sets the project trains and is checked on: ``make fetch-data``.

Every file comes from its authors' public git repository at a pinned commit (``sources.json`` beside
this module): the YTVF and TNUA annotations, the real Iowa violin notes, the real room impulse
responses and the real Coler2011 violin phrases. The result has the layout of ``../shared/data``::

    data/sources/ytvf/*.csv, COLUMNS.md           data/sources/real/iowa_violin/*.flac, notes.csv
    data/sources/tnua/*.csv, COLUMNS.md           data/sources/real/rooms/*.flac, LICENSE-voxengo.txt
    data/sources/SOURCES.md (what came from where, licences)    data/sources/real/coler2011_violin/…

How it stays honest and cheap:

- **Pinned and verified.** Each file is read from ``COMMIT:PATH`` of its repository; git checks every
  object it receives against its hash (``fetch.fsckObjects``), so the commit pins the bytes. The
  annotation files also carry a sha256 that the delivered file must match.
- **Small.** One bare, blob-less clone per repository (``--filter=blob:none``: commits and trees
  only), then only the blobs the manifest names, in one request per commit.
- **Resumable.** The clones are kept in ``data/sources/.git-cache``; every delivered file is
  written to a temporary name and renamed, and recorded with its sha256 in ``.fetched.json``; a
  second run checks what is there and fetches only what is missing or does not match.
- **Clear when offline.** A repository that cannot be reached ends the run with one line naming
  the host and what to do instead, never a traceback.

Tested offline against local mirrors (``--base-url file:///…``): ``tests/test_fetch.py``.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

MANIFEST = Path(__file__).with_name("sources.json")
DEFAULT_BASE_URL = "https://github.com/"
DEFAULT_OUT = Path("data/sources")
RECORD = ".fetched-{}.json"  # one per set: two sets may deliver into one folder
# git's words for a remote it could not reach (as opposed to one that answered with an error)
_OFFLINE = re.compile(r"could not resolve host|failed to connect|connection refused|network is unreachable|"
                      r"connection timed out|timed out|could not read from remote|unable to access|"
                      r"temporary failure in name resolution|no route to host", re.I)


def default_data_root() -> Path:
    """Where the data sets are read from when none is given, as ``make`` chooses: ``SYNCVIOLIN_DATA``,
    else ``../shared/data`` beside the checkout when it is there, else ``data/sources`` (what this
    module writes)."""
    if os.environ.get("SYNCVIOLIN_DATA"):
        return Path(os.environ["SYNCVIOLIN_DATA"])
    repo = Path(__file__).resolve().parents[1]
    shared = repo.parent / "shared" / "data"
    return shared if shared.is_dir() else repo / DEFAULT_OUT


class FetchError(RuntimeError):
    """What went wrong, said for the person who ran the command."""


class OfflineError(FetchError):
    pass


# ----------------------------------------------------------------------------- the manifest
@dataclass(frozen=True)
class Item:
    """One delivered file: ``path`` at ``commit`` of the set's repository, written as ``to``."""

    commit: str
    path: str
    to: str
    sha256: str | None = None  # of the fetched file (annotations: the delivered bytes are the fetched ones)
    convert: str | None = None  # CONVERTERS key; the set's when not given
    frames: int | None = None  # audio: the delivered file's length and rate, checked after conversion
    sr: int | None = None


@dataclass(frozen=True)
class DataSet:
    name: str
    repo: str  # owner/name
    into: str  # folder under the output root
    title: str
    licence: str
    convert: str  # how a fetched file becomes a delivered one (CONVERTERS)
    items: tuple[Item, ...]
    docs: tuple[Item, ...] = field(default=())  # column notes and licences, copied as they are
    shipped: dict[str, str] = field(default_factory=dict)  # delivered name → a file shipped with this module

    def every(self) -> tuple[Item, ...]:
        return (*self.items, *self.docs)


def load_manifest(path: Path | None = None) -> dict[str, DataSet]:
    raw = json.loads((path or MANIFEST).read_text())
    sets = {}
    for name, d in raw["sets"].items():
        sets[name] = DataSet(
            name=name, repo=d["repo"], into=d["into"], title=d["title"], licence=d["licence"],
            convert=d.get("convert", "copy"), shipped=d.get("shipped", {}),
            items=tuple(Item(**it) for it in d["items"]), docs=tuple(Item(**it) for it in d.get("docs", ())))
    return sets


# ----------------------------------------------------------------------------- git
def _git(args: list[str], cwd: Path | None = None, input: bytes | None = None) -> bytes:
    env = dict(os.environ, GIT_TERMINAL_PROMPT="0", GIT_ASKPASS="true", LC_ALL="C")
    proc = subprocess.run(["git", *args], cwd=cwd, input=input, capture_output=True, env=env)
    if proc.returncode != 0:
        lines = proc.stderr.decode(errors="replace").strip().splitlines()
        said = [ln for ln in lines if ln.startswith(("fatal:", "error:"))] or lines[-1:]
        raise FetchError(said[0] if said else f"git {args[0]} failed ({proc.returncode})")
    return proc.stdout


class Repository:
    """A bare, blob-less clone of one remote, kept between runs; blobs are fetched as they are asked for."""

    def __init__(self, url: str, cache: Path):
        self.url, self.dir = url, cache

    def _remote(self, args: list[str]) -> bytes:
        try:
            return _git(args, cwd=self.dir if self.dir.exists() else None)
        except FetchError as e:
            if _OFFLINE.search(str(e)):
                host = re.sub(r"^[a-z+]+://([^/]+).*$", r"\1", self.url)
                raise OfflineError(
                    f"cannot reach {host} ({e}). make fetch-data needs the network; elsewhere copy the "
                    "data sets in the layout of data/sources by hand, or pass DATA=/path/to/data") from None
            raise FetchError(f"{self.url}: {e}") from None

    def ensure(self) -> None:
        if (self.dir / "HEAD").exists():
            return
        tmp = self.dir.with_name(self.dir.name + ".partial")
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.parent.mkdir(parents=True, exist_ok=True)
        self._remote(["-c", "fetch.fsckObjects=true", "clone", "--quiet", "--bare", "--filter=blob:none",
                      self.url, str(tmp)])
        _git(["config", "fetch.fsckObjects", "true"], cwd=tmp)
        _git(["config", "transfer.fsckObjects", "true"], cwd=tmp)
        tmp.rename(self.dir)

    def has_commit(self, commit: str) -> bool:
        try:
            _git(["cat-file", "-e", f"{commit}^{{commit}}"], cwd=self.dir)
            return True
        except FetchError:
            return False

    def read(self, commit: str, paths: Iterable[str]) -> dict[str, bytes]:
        """The files at ``commit``: missing blobs fetched in one request, every blob checked by git."""
        paths = list(paths)
        if not self.has_commit(commit):
            self._remote(["fetch", "--quiet", "--filter=blob:none", "origin", commit])
            if not self.has_commit(commit):
                raise FetchError(f"{self.url} has no commit {commit}")
        tree = _git(["ls-tree", "-z", commit, "--", *paths], cwd=self.dir).split(b"\0")
        oid = {}
        for entry in filter(None, tree):
            meta, name = entry.split(b"\t", 1)
            oid[name.decode()] = meta.split()[2].decode()
        absent = [p for p in paths if p not in oid]
        if absent:
            raise FetchError(f"{self.url} at {commit[:10]} has no {absent[0]!r}"
                             + (f" (and {len(absent) - 1} more)" if len(absent) > 1 else ""))
        missing = self._missing_blobs(commit, set(oid.values()))
        if missing:
            self._remote(["-c", "fetch.negotiationAlgorithm=noop", "fetch", "--quiet", "--no-tags",
                          "--no-write-fetch-head", "--filter=blob:none", "origin", *sorted(missing)])
        return {p: self._blob(oid[p]) for p in paths}

    def _missing_blobs(self, commit: str, wanted: set[str]) -> set[str]:
        out = _git(["rev-list", "--objects", "--missing=print", "--no-walk", commit], cwd=self.dir)
        absent = {line[1:].split()[0] for line in out.decode().splitlines() if line.startswith("?")}
        return wanted & absent

    def _blob(self, oid: str) -> bytes:
        return _git(["cat-file", "blob", oid], cwd=self.dir)


# ----------------------------------------------------------------------------- conversions
def _decode(data: bytes) -> tuple[np.ndarray, int]:
    import soundfile as sf

    audio, sr = sf.read(io.BytesIO(data), dtype="float32", always_2d=True)
    return audio, int(sr)


def _flac(audio: np.ndarray, sr: int) -> bytes:
    import soundfile as sf

    buf = io.BytesIO()
    sf.write(buf, audio, sr, format="FLAC", subtype="PCM_16")
    return buf.getvalue()


def convert_copy(data: bytes) -> bytes:
    return data


def convert_flac(data: bytes) -> bytes:
    """Any audio file libsndfile reads → 16-bit FLAC, channels and rate kept."""
    audio, sr = _decode(data)
    return _flac(audio, sr)


def convert_flac_mono(data: bytes) -> bytes:
    """Any audio file libsndfile reads → 16-bit mono FLAC (the mean of the channels), rate kept."""
    audio, sr = _decode(data)
    return _flac(audio.mean(axis=1), sr)


CONVERTERS: dict[str, Callable[[bytes], bytes]] = {
    "copy": convert_copy, "flac": convert_flac, "flac_mono": convert_flac_mono}

_NOTE = re.compile(r"_sul([EADG])_([A-G]b?)(\d)\.flac$")
_PC = {"C": 0, "Db": 1, "D": 2, "Eb": 3, "E": 4, "F": 5, "Gb": 6, "G": 7, "Ab": 8, "A": 9, "Bb": 10, "B": 11}


def iowa_notes_csv(folder: Path) -> str:
    """``notes.csv`` of the Iowa notes, read off the delivered file names and files (as in ../shared/data)."""
    import soundfile as sf

    rows = ["file,string,note,midi,dynamic,articulation,seconds,sample_rate"]
    for f in sorted(folder.glob("*.flac"), key=lambda p: (_note(p)[1], _midi(p))):
        m = _note(f)
        info = sf.info(str(f))
        seconds = round(info.frames / info.samplerate, 3)
        rows.append(f"{f.name},{m[1]},{m[2]}{m[3]},{_midi(f)},ff,arco,{seconds},{info.samplerate}")
    return "\n".join(rows) + "\n"


def _note(f: Path) -> re.Match:
    m = _NOTE.search(f.name)
    if m is None:
        raise FetchError(f"{f}: not an Iowa note file name (…_sul<string>_<note><octave>.flac)")
    return m


def _midi(f: Path) -> int:
    m = _note(f)
    return 12 * (int(m[3]) + 1) + _PC[m[2]]


# What a set writes once its files are in: file name → its text, made from the delivered files (so a
# resumed run writes the same).
FINISHERS: dict[str, Callable[[Path], dict[str, Callable[[], str]]]] = {
    "iowa_violin": lambda folder: {"notes.csv": lambda: iowa_notes_csv(folder)},
}


# ----------------------------------------------------------------------------- delivery
def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.part")
    tmp.write_bytes(data)
    tmp.replace(path)


class Record:
    """``.fetched-SET.json``: delivered name → the pin it came from and the sha256 written."""

    def __init__(self, folder: Path, name: str):
        self.path = folder / RECORD.format(name)
        self.entries: dict[str, dict] = json.loads(self.path.read_text()) if self.path.exists() else {}

    def done(self, item: Item, folder: Path) -> bool:
        e = self.entries.get(item.to)
        target = folder / item.to
        if not e or e.get("commit") != item.commit or e.get("path") != item.path or not target.exists():
            return False
        return sha256(target.read_bytes()) == e["sha256"]

    def add(self, item: Item, digest: str) -> None:
        self.entries[item.to] = {"commit": item.commit, "path": item.path, "sha256": digest}
        _write(self.path, json.dumps(self.entries, indent=1, sort_keys=True).encode())


def _progress(total: int, desc: str, quiet: bool):
    try:
        from tqdm import tqdm
    except ImportError:  # the runtime install has no tqdm: a line per set then
        tqdm = None
    if tqdm is None or quiet:
        class _Plain:
            def update(self, n: int = 1) -> None: ...
            def close(self) -> None: ...
        if not quiet:
            print(f"{desc}: {total} files", flush=True)
        return _Plain()
    return tqdm(total=total, desc=desc, unit="file", leave=True)


def fetch_set(ds: DataSet, out: Path, base_url: str, quiet: bool = False) -> dict:
    """Deliver one data set into ``out/ds.into``; returns counts (fetched, kept, bytes)."""
    folder = out / ds.into
    folder.mkdir(parents=True, exist_ok=True)
    record = Record(folder, ds.name)
    wanted = [it for it in ds.every() if not record.done(it, folder)]
    kept = len(ds.every()) - len(wanted)
    bar = _progress(len(ds.every()), ds.name, quiet)
    bar.update(kept)
    if wanted:
        url = base_url.rstrip("/") + "/" + ds.repo + ".git"
        repo = Repository(url, out / ".git-cache" / f"{ds.name}.git")
        repo.ensure()
        by_commit: dict[str, list[Item]] = {}
        for it in wanted:
            by_commit.setdefault(it.commit, []).append(it)
        docs = set(ds.docs)
        for commit, items in by_commit.items():
            blobs = repo.read(commit, sorted({it.path for it in items}))
            for it in items:
                raw = blobs[it.path]
                if it.sha256 and sha256(raw) != it.sha256:
                    raise FetchError(f"{ds.repo} {it.commit[:10]}:{it.path}: sha256 {sha256(raw)} is not the "
                                     f"pinned {it.sha256}; nothing of it was written")
                data = raw if it in docs else CONVERTERS[it.convert or ds.convert](raw)
                if it.frames is not None:
                    _check_audio(data, it, ds)
                _write(folder / it.to, data)
                record.add(it, sha256(data))
                bar.update(1)
    bar.close()
    for name, shipped in ds.shipped.items():
        _write(folder / name, (MANIFEST.parent / shipped).read_bytes())
    for name, make in FINISHERS.get(ds.name, lambda f: {})(folder).items():
        _write(folder / name, make().encode())
    size = sum(f.stat().st_size for f in folder.iterdir() if f.is_file())
    return {"fetched": len(wanted), "kept": kept, "bytes": size}


def _check_audio(data: bytes, it: Item, ds: DataSet) -> None:
    audio, sr = _decode(data)
    if (len(audio), sr) != (it.frames, it.sr):
        raise FetchError(f"{ds.repo} {it.commit[:10]}:{it.path}: {len(audio)} frames at {sr} Hz, not the "
                         f"pinned {it.frames} at {it.sr} Hz; nothing of it was written")


def write_sources_md(sets: Iterable[DataSet], out: Path, base_url: str) -> None:
    lines = ["# Data sets fetched by `make fetch-data` (python -m offline_train.fetch)", "",
             "Each file was read from its repository at the commit named here; `.fetched.json` in each "
             "folder lists every file with its commit, path and the sha256 written.", ""]
    for ds in sets:
        commits = sorted({it.commit for it in ds.items})
        lines += [f"## {ds.into}/ — {ds.title}", "",
                  f"- from: {base_url.rstrip('/')}/{ds.repo} at {', '.join(c[:12] for c in commits)}",
                  f"- files: {len(ds.items)}"
                  + (f", with {', '.join([d.to for d in ds.docs] + list(ds.shipped))}" if ds.docs else ""),
                  f"- licence: {ds.licence}", ""]
    _write(out / "SOURCES.md", "\n".join(lines).encode())


def fetch(names: Iterable[str] | None = None, out: Path = DEFAULT_OUT, base_url: str = DEFAULT_BASE_URL,
          manifest: Path | None = None, quiet: bool = False) -> dict[str, dict]:
    sets = load_manifest(manifest)
    names = list(names or sets)
    unknown = [n for n in names if n not in sets]
    if unknown:
        raise FetchError(f"unknown data set {unknown[0]!r}; expected one of {', '.join(sets)}")
    out.mkdir(parents=True, exist_ok=True)
    done = {n: fetch_set(sets[n], out, base_url, quiet) for n in names}
    write_sources_md([ds for ds in sets.values() if (out / ds.into / RECORD.format(ds.name)).exists()], out,
                     base_url)
    return done


def main(argv: list[str] | None = None) -> int:
    sets = load_manifest()
    ap = argparse.ArgumentParser(prog="python -m offline_train.fetch", description=__doc__.split("\n\n")[0])
    ap.add_argument("names", nargs="*", metavar="SET",
                    help=f"data sets to fetch (default all: {', '.join(sets)})")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output root (data/sources)")
    ap.add_argument("--base-url", default=os.environ.get("SYNCVIOLIN_FETCH_BASE_URL", DEFAULT_BASE_URL),
                    help="where the repositories live: OWNER/NAME.git is appended (a mirror: file:///path/)")
    ap.add_argument("--list", action="store_true", help="list the data sets and their pins, fetch nothing")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    if args.list:
        for ds in sets.values():
            commits = ", ".join(sorted({it.commit[:10] for it in ds.items}))
            print(f"{ds.name:18s} {len(ds.items):4d} files  {ds.repo} @ {commits}  → {args.out / ds.into}")
        return 0
    try:
        done = fetch(args.names, args.out, args.base_url, quiet=args.quiet)
    except FetchError as e:
        print(f"fetch: {e}", file=sys.stderr)
        return 2
    for name, d in done.items():
        print(f"{name}: {d['fetched']} fetched, {d['kept']} already there, {d['bytes'] / 1e6:.1f} MB "
              f"in {args.out / sets[name].into}")
    print(f"licences and pins: {args.out / 'SOURCES.md'}; `make data` and `make test` read {args.out} "
          "when ../shared/data is absent and DATA is not given")
    return 0


if __name__ == "__main__":
    sys.exit(main())
