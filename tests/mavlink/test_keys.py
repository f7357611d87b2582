from __future__ import annotations

import stat

import pytest

from colloc.base.errors import ConfigError
from colloc.mavlink import keys


def test_generate_then_load_round_trips_with_private_mode(tmp_path):
    path = tmp_path / "swarm.key"
    key = keys.generate_key(path)
    assert len(key) == 32
    assert keys.load_key(path) == key
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert path.read_text().strip() == key.hex()


def test_generate_refuses_to_overwrite(tmp_path):
    path = tmp_path / "swarm.key"
    keys.generate_key(path)
    with pytest.raises(ConfigError, match="refusing"):
        keys.generate_key(path)
    assert keys.generate_key(path, overwrite=True) == keys.load_key(path)


def test_raw_32_byte_key_file(tmp_path):
    path = tmp_path / "raw.key"
    path.write_bytes(bytes(range(100, 132)))
    assert keys.load_key(path) == bytes(range(100, 132))


@pytest.mark.parametrize("content", [b"abc", b"zz" * 32, b"00" * 31, b""])
def test_bad_key_files_raise(tmp_path, content):
    path = tmp_path / "bad.key"
    path.write_bytes(content)
    with pytest.raises(ConfigError):
        keys.load_key(path)


def test_missing_key_file_names_the_path(tmp_path):
    with pytest.raises(ConfigError, match="nope.key"):
        keys.load_key(tmp_path / "nope.key")


def test_cli_generate_and_fingerprint(tmp_path, capsys):
    path = tmp_path / "k"
    assert keys.main(["generate", str(path)]) == 0
    assert keys.main(["fingerprint", str(path)]) == 0
    out = capsys.readouterr().out
    assert keys.load_key(path).hex() not in out  # never print the secret


def test_passphrase_key_matches_sha256():
    import hashlib

    assert keys.key_from_passphrase("swarm") == hashlib.sha256(b"swarm").digest()


def test_force_onto_a_0644_key_makes_it_0600(tmp_path):
    """``--force`` used to keep an existing file's 0644."""
    path = tmp_path / "swarm.key"
    path.write_text("00" * 32)
    path.chmod(0o644)
    assert keys.main(["generate", "--force", str(path)]) == 0
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert keys.load_key(path) != bytes(32)
    assert [p.name for p in tmp_path.iterdir()] == ["swarm.key"]  # no temporary left


def test_a_key_readable_by_others_warns(tmp_path):
    path = tmp_path / "swarm.key"
    keys.generate_key(path)
    path.chmod(0o640)
    with pytest.warns(keys.KeyFileWarning, match="chmod 600"):
        keys.load_key(path)
    path.chmod(0o600)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        keys.load_key(path)


def test_generate_into_a_missing_folder_is_a_clear_error(tmp_path, capsys):
    from colloc.apps.cli import main as colloc_main

    with pytest.raises(FileNotFoundError):
        keys.generate_key(tmp_path / "no" / "swarm.key")
    assert colloc_main(["key", "generate", str(tmp_path / "no" / "swarm.key")]) == 1
    err = capsys.readouterr().err
    assert "does not exist" in err and "Traceback" not in err
    assert not (tmp_path / "no").exists()
