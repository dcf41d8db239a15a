"""Content digests of weights files are computed once and follow in-place rewrites."""

from __future__ import annotations

import builtins
import hashlib

import pytest

from vstrong.utils import hashing


@pytest.fixture(autouse=True)
def memo_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setattr(hashing, "_memo", {})


def test_digest_is_remembered_and_follows_rewrites(tmp_path, monkeypatch):
    f = tmp_path / "w.bin"
    f.write_bytes(b"a" * 1000)
    d1 = hashing.file_digest(f)
    assert d1 == hashlib.sha256(b"a" * 1000).hexdigest()
    assert len(list(hashing.hash_cache_dir().iterdir())) == 1
    # A new process (empty in-memory memo) reads the remembered digest, not the file.
    monkeypatch.setattr(hashing, "_memo", {})
    real_open = builtins.open

    def no_reading(path, mode="r", *a, **kw):
        assert not (str(path) == str(f.resolve()) and "b" in mode), "file re-read"
        return real_open(path, mode, *a, **kw)

    monkeypatch.setattr(builtins, "open", no_reading)
    assert hashing.file_digest(f) == d1
    monkeypatch.setattr(builtins, "open", real_open)
    # Rewritten in place with the same size: a new digest.
    f.write_bytes(b"b" * 1000)
    assert hashing.file_digest(f) == hashlib.sha256(b"b" * 1000).hexdigest()


def test_tree_digest_covers_names_and_contents(tmp_path):
    d = tmp_path / "model"
    (d / "sub").mkdir(parents=True)
    (d / "config.json").write_text("{}")
    (d / "sub" / "w.safetensors").write_bytes(b"xyz")
    first = hashing.tree_digest(d)
    (d / ".hidden").write_text("ignored")
    assert hashing.tree_digest(d) == first
    (d / "sub" / "w.safetensors").write_bytes(b"xyw")
    assert hashing.tree_digest(d) != first
    assert hashing.tree_digest(d / "config.json") == hashlib.sha256(b"{}").hexdigest()
    with pytest.raises(FileNotFoundError):
        hashing.tree_digest(tmp_path / "missing")


def test_unwritable_memo_is_not_an_error(tmp_path, monkeypatch):
    blocker = tmp_path / "ro"
    blocker.write_text("a file where the memo folder should be")
    monkeypatch.setenv("XDG_CACHE_HOME", str(blocker))
    f = tmp_path / "w.bin"
    f.write_bytes(b"c")
    assert hashing.file_digest(f) == hashlib.sha256(b"c").hexdigest()
