"""offline_train.fetch against local mirrors: pinned commits, verified files, blob-less clones, resume."""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from conftest import data_dir

from offline_train import fetch as F


def git(repo: Path, *args: str) -> str:
    env = {"GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t",
           "GIT_COMMITTER_EMAIL": "t@t", "PATH": "/usr/bin:/bin", "HOME": str(repo)}
    proc = subprocess.run(["git", *args], cwd=repo, check=True, capture_output=True, text=True, env=env)
    return proc.stdout


def commit_files(repo: Path, files: dict[str, bytes], message: str) -> str:
    for path, data in files.items():
        (repo / path).parent.mkdir(parents=True, exist_ok=True)
        (repo / path).write_bytes(data)
    git(repo, "add", "-A")
    git(repo, "commit", "-q", "-m", message)
    return git(repo, "rev-parse", "HEAD").strip()


def wav(seconds: float, sr: int = 44_100, f0: float = 440.0) -> bytes:
    import io

    t = np.arange(int(seconds * sr)) / sr
    stereo = np.stack([0.5 * np.sin(2 * np.pi * f0 * t), 0.3 * np.sin(2 * np.pi * f0 * t)], axis=1)
    buf = io.BytesIO()
    sf.write(buf, stereo, sr, format="WAV", subtype="PCM_16")
    return buf.getvalue()


@pytest.fixture
def mirror(tmp_path):
    """Two repositories served from a folder, the way a remote serves them (partial clone allowed)."""
    root = tmp_path / "mirror"
    notes = root / "someone" / "annotations.git"
    notes.mkdir(parents=True)
    git(notes, "init", "-q", "-b", "main")
    a = b"pitch,start\n69,0\n71,1\n"
    b = b"pitch,start\r\n74,0\r\n"
    c1 = commit_files(notes, {"old dir/a.csv": a, "README.md": b"columns: pitch, start\n",
                              "big/unused.bin": np.random.default_rng(0).bytes(200_000)}, "first")
    git(notes, "mv", "old dir", "csv")
    c2 = commit_files(notes, {"csv/b.csv": b}, "second")
    audio = root / "someone" / "samples.git"
    audio.mkdir(parents=True)
    git(audio, "init", "-q", "-b", "main")
    c3 = commit_files(audio, {"mis/Violin.arco.ff.sulD.A4.stereo.wav": wav(0.5),
                              "mis/Violin.arco.ff.sulG.G3.stereo.wav": wav(0.25, f0=196.0),
                              "mis/Violin.arco.ff.sulA.A4.stereo.wav": wav(0.1)}, "samples")
    for repo in (notes, audio):
        git(repo, "config", "uploadpack.allowFilter", "true")
        git(repo, "config", "uploadpack.allowAnySHA1InWant", "true")
    manifest = {"sets": {
        "notes": {"repo": "someone/annotations", "into": "notes", "title": "two annotated pieces",
                  "licence": "MIT (LICENSE in the repository)", "convert": "copy",
                  "items": [{"commit": c1, "path": "old dir/a.csv", "to": "a.csv", "sha256": F.sha256(a)},
                            {"commit": c2, "path": "csv/b.csv", "to": "b.csv", "sha256": F.sha256(b)}],
                  "docs": [{"commit": c2, "path": "README.md", "to": "COLUMNS.md"}]},
        "iowa_violin": {"repo": "someone/samples", "into": "real/iowa_violin", "title": "violin notes",
                        "licence": "free for any project", "convert": "flac_mono",
                        "items": [{"commit": c3, "path": "mis/Violin.arco.ff.sulD.A4.stereo.wav",
                                   "to": "violin_arco_ff_sulD_A4.flac", "frames": 22_050, "sr": 44_100},
                                  {"commit": c3, "path": "mis/Violin.arco.ff.sulG.G3.stereo.wav",
                                   "to": "violin_arco_ff_sulG_G3.flac"}]},
    }}
    path = tmp_path / "sources.json"
    path.write_text(json.dumps(manifest))
    return {"base": f"file://{root}/", "root": root, "manifest": path, "a": a, "b": b, "c1": c1, "c2": c2}


def run(m, out, names=None):
    return F.fetch(names, out, m["base"], manifest=m["manifest"], quiet=True)


def test_fetches_pinned_files_from_their_commits_verified_and_small(mirror, tmp_path):
    out = tmp_path / "sources"
    done = run(mirror, out)
    assert done["notes"]["fetched"] == 3 and done["iowa_violin"]["fetched"] == 2
    # copied byte for byte, from two commits and two folders, CRLF kept
    assert (out / "notes" / "a.csv").read_bytes() == mirror["a"]
    assert (out / "notes" / "b.csv").read_bytes() == mirror["b"]
    assert (out / "notes" / "COLUMNS.md").read_text() == "columns: pitch, start\n"
    # audio converted to mono 16-bit FLAC at its own rate; notes.csv read off the files
    info = sf.info(str(out / "real/iowa_violin/violin_arco_ff_sulD_A4.flac"))
    assert (info.channels, info.samplerate, info.subtype, info.frames) == (1, 44_100, "PCM_16", 22_050)
    mono, _ = sf.read(str(out / "real/iowa_violin/violin_arco_ff_sulD_A4.flac"))
    assert np.max(np.abs(mono)) == pytest.approx(0.4, abs=1e-3)  # the mean of 0.5 and 0.3
    assert (out / "real/iowa_violin/notes.csv").read_text().splitlines() == [
        "file,string,note,midi,dynamic,articulation,seconds,sample_rate",
        "violin_arco_ff_sulD_A4.flac,D,A4,69,ff,arco,0.5,44100",
        "violin_arco_ff_sulG_G3.flac,G,G3,55,ff,arco,0.25,44100"]
    # every delivered file recorded with its pin and sha256
    rec = json.loads((out / "notes" / F.RECORD.format("notes")).read_text())
    assert rec["b.csv"] == {"commit": mirror["c2"], "path": "csv/b.csv", "sha256": F.sha256(mirror["b"])}
    sources = (out / "SOURCES.md").read_text()
    assert "someone/annotations" in sources and mirror["c1"][:12] in sources and "MIT" in sources
    # the clone holds commits and trees, and only the blobs that were asked for
    cache = out / ".git-cache" / "notes.git"
    missing = git(cache, "rev-list", "--objects", "--missing=print", "--no-walk", mirror["c1"])
    big = git(mirror["root"] / "someone/annotations.git", "rev-parse", f"{mirror['c1']}:big/unused.bin")
    big = big.strip()
    assert f"?{big}" in missing.split()
    assert not list(out.rglob(".*.part"))


def test_a_second_run_fetches_what_is_missing_or_wrong_and_needs_no_remote_when_complete(mirror, tmp_path):
    out = tmp_path / "sources"
    run(mirror, out)
    (out / "notes" / "a.csv").unlink()
    (out / "real/iowa_violin/violin_arco_ff_sulG_G3.flac").write_bytes(b"truncated")
    done = run(mirror, out)
    assert (done["notes"]["fetched"], done["notes"]["kept"]) == (1, 2)
    assert (done["iowa_violin"]["fetched"], done["iowa_violin"]["kept"]) == (1, 1)
    assert (out / "notes" / "a.csv").read_bytes() == mirror["a"]
    assert sf.info(str(out / "real/iowa_violin/violin_arco_ff_sulG_G3.flac")).frames == 11_025
    # complete: the remote is not asked again
    shutil.move(mirror["root"], tmp_path / "gone")
    done = run(mirror, out)
    assert all(d["fetched"] == 0 for d in done.values())


def test_an_interrupted_clone_is_started_again(mirror, tmp_path):
    out = tmp_path / "sources"
    partial = out / ".git-cache" / "notes.git.partial"
    partial.mkdir(parents=True)
    (partial / "junk").write_text("left by a killed run")
    assert run(mirror, out, ["notes"])["notes"]["fetched"] == 3
    assert not partial.exists() and (out / ".git-cache" / "notes.git" / "HEAD").exists()


def test_a_file_that_does_not_match_its_checksum_is_refused_and_not_written(mirror, tmp_path):
    m = json.loads(mirror["manifest"].read_text())
    m["sets"]["notes"]["items"][0]["sha256"] = "0" * 64
    mirror["manifest"].write_text(json.dumps(m))
    out = tmp_path / "sources"
    with pytest.raises(F.FetchError, match=r"old dir/a\.csv: sha256 [0-9a-f]{64} is not the pinned 0{64}"):
        run(mirror, out, ["notes"])
    assert not (out / "notes" / "a.csv").exists()


def test_audio_of_another_length_than_pinned_is_refused(mirror, tmp_path):
    m = json.loads(mirror["manifest"].read_text())
    m["sets"]["iowa_violin"]["items"][0]["frames"] = 22_051
    mirror["manifest"].write_text(json.dumps(m))
    pinned = r"A4\.stereo\.wav: 22050 frames at 44100 Hz, not the pinned 22051"
    with pytest.raises(F.FetchError, match=pinned):
        run(mirror, tmp_path / "sources", ["iowa_violin"])


def test_a_pin_the_repository_does_not_have_is_named(mirror, tmp_path):
    m = json.loads(mirror["manifest"].read_text())
    m["sets"]["notes"]["items"][1]["path"] = "csv/c.csv"
    mirror["manifest"].write_text(json.dumps(m))
    with pytest.raises(F.FetchError, match=r"has no 'csv/c\.csv'"):
        run(mirror, tmp_path / "sources", ["notes"])
    m["sets"]["notes"]["items"][1]["commit"] = "1" * 40
    mirror["manifest"].write_text(json.dumps(m))
    with pytest.raises(F.FetchError):
        run(mirror, tmp_path / "sources", ["notes"])


def test_unreachable_remote_is_one_clear_line(mirror, tmp_path, capsys, monkeypatch):
    with socket.socket() as s:  # a loopback port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.setattr(F, "MANIFEST", mirror["manifest"])
    rc = F.main(["notes", "--out", str(tmp_path / "sources"), "--base-url", f"http://127.0.0.1:{port}/",
                 "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith(f"fetch: cannot reach 127.0.0.1:{port}") and "DATA=" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_unknown_set_is_named(mirror, tmp_path):
    with pytest.raises(F.FetchError, match="unknown data set 'nope'; expected one of notes, iowa_violin"):
        run(mirror, tmp_path / "sources", ["nope"])


def test_progress_is_shown_per_set(mirror, tmp_path, capsys):
    F.fetch(["notes"], tmp_path / "sources", mirror["base"], manifest=mirror["manifest"])
    err = capsys.readouterr().err
    assert "notes" in err and "3/3" in err


# ----------------------------------------------------------------------------- the shipped manifest
def test_the_manifest_pins_every_set_and_file():
    sets = F.load_manifest()
    assert list(sets) == ["ytvf", "tnua", "iowa_violin", "rooms", "seminar_room", "coler2011_violin"]
    for ds in sets.values():
        assert ds.items and ds.licence
        for it in ds.every():
            assert len(it.commit) == 40 and int(it.commit, 16) >= 0
            assert (it.convert or ds.convert) in F.CONVERTERS
            # every file is pinned beyond its commit: annotations by sha256, audio by length and rate
            assert it in ds.docs or it.sha256 or (it.frames and it.sr), it
        assert len({it.to for it in ds.every()}) == len(ds.every())
    assert len(sets["ytvf"].items) == 24 and len(sets["tnua"].items) == 120
    assert len(sets["iowa_violin"].items) == 58 and len(sets["rooms"].items) == 25


@pytest.mark.parametrize("name", ["ytvf", "tnua"])
def test_the_pinned_checksums_are_those_of_the_reference_copy(name):
    folder = data_dir(name)
    for it in F.load_manifest()[name].items:
        assert F.sha256((folder / it.to).read_bytes()) == it.sha256, it.to


@pytest.mark.parametrize("folder", ["real/iowa_violin", "real/rooms", "real/coler2011_violin"])
def test_the_audio_sets_deliver_the_files_of_the_reference_copy(folder):
    """Every file of the reference copy is delivered, and audio of the pinned length and rate."""
    ref = data_dir(folder)
    delivered = set()
    for ds in F.load_manifest().values():
        if ds.into == folder:
            made = F.FINISHERS.get(ds.name, lambda f: {})(ref)
            delivered |= {it.to for it in ds.items} | set(ds.shipped) | set(made)
            for it in ds.items:
                if it.frames:
                    info = sf.info(str(ref / it.to))
                    assert (info.frames, info.samplerate) == (it.frames, it.sr), it.to
                if it.sha256:
                    assert F.sha256((ref / it.to).read_bytes()) == it.sha256, it.to
    assert delivered == {p.name for p in ref.iterdir()}


def test_iowa_notes_csv_is_that_of_the_reference_copy():
    ref = data_dir("real/iowa_violin")
    assert F.iowa_notes_csv(ref) == (ref / "notes.csv").read_text()
