"""`coff keys gen` and `coff node` on bad input: one error line naming the culprit, exit 2, nothing lost."""
import stat
from pathlib import Path

import pytest

import coff.v2v.nodes as nodes
import coff.v2v.transport as transport
from coff.cli import main
from coff.v2v.keys import generate_keys, load_private_key, load_public_key


def _snapshot(root: Path) -> dict:
    """Every file and folder under ``root``: bytes and mode (folders: None)."""
    return {str(p.relative_to(root)): (None if p.is_dir() else p.read_bytes(), stat.S_IMODE(p.lstat().st_mode))
            for p in sorted(root.rglob("*"))}


def _one_error(capsys, command: str, *needles: str) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"coff {command}: error: "), lines[0]
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


# ------------------------------------------------------------------------------------ keys gen

def test_keys_gen_writes_private_keys_0600_and_matching_public_keys(tmp_path, capsys):
    out = tmp_path / "keys"
    assert main(["keys", "gen", "--ids", "1", "2", "--out", str(out)]) == 0
    for i in (1, 2):
        key = out / f"{i}.key"
        assert stat.S_IMODE(key.stat().st_mode) == 0o600
        assert load_private_key(key).public_key() == load_public_key(out / "trust" / f"{i}.pem")
    assert not [p for p in out.rglob("*.tmp")]


def test_keys_gen_out_is_a_file(tmp_path, capsys):
    out = tmp_path / "keys"
    out.write_bytes(b"my notes\n")
    before = _snapshot(tmp_path)
    assert main(["keys", "gen", "--ids", "1", "--out", str(out)]) == 2
    _one_error(capsys, "keys", f"--out {out} is a file, expected a folder")
    assert _snapshot(tmp_path) == before


def test_keys_gen_trust_is_a_file(tmp_path, capsys):
    out = tmp_path / "keys"
    out.mkdir()
    (out / "trust").write_bytes(b"not a folder")
    before = _snapshot(tmp_path)
    assert main(["keys", "gen", "--ids", "1", "--out", str(out)]) == 2
    _one_error(capsys, "keys", "--out", str(out / "trust"), "is a file, expected a folder")
    assert _snapshot(tmp_path) == before


@pytest.mark.parametrize("remove", [None, "2.key", "trust/2.pem"])
def test_keys_gen_refuses_existing_keys_and_changes_nothing(tmp_path, capsys, remove):
    out = tmp_path / "keys"
    generate_keys([1, 2], out)
    if remove:
        (out / remove).unlink()
    before = _snapshot(tmp_path)
    assert main(["keys", "gen", "--ids", "2", "3", "--out", str(out)]) == 2
    existing = [out / n for n in ("2.key", "trust/2.pem") if n != remove]
    line = _one_error(capsys, "keys", "--overwrite", "--out", *map(str, existing))
    assert "3.key" not in line and "1.key" not in line
    assert _snapshot(tmp_path) == before  # byte-identical, same modes, and 3.key not written


def test_keys_gen_overwrite_replaces_only_the_named_keys(tmp_path, capsys):
    out = tmp_path / "keys"
    generate_keys([1, 2], out)
    (out / "2.key").chmod(0o644)  # an old key left readable: replaced by a 0600 one
    before = _snapshot(tmp_path)
    assert main(["keys", "gen", "--ids", "2", "3", "--out", str(out), "--overwrite"]) == 0
    after = _snapshot(tmp_path)
    for name in ("keys/1.key", "keys/trust/1.pem"):
        assert after[name] == before[name]
    for name in ("keys/2.key", "keys/trust/2.pem"):
        assert after[name][0] != before[name][0]
    for i in (2, 3):
        assert stat.S_IMODE((out / f"{i}.key").stat().st_mode) == 0o600
        assert load_private_key(out / f"{i}.key").public_key() == load_public_key(out / "trust" / f"{i}.pem")
    assert not [p for p in out.rglob("*.tmp")]


def test_keys_gen_negative_id(tmp_path, capsys):
    assert main(["keys", "gen", "--ids", "-1", "--out", str(tmp_path / "keys")]) == 2
    _one_error(capsys, "keys", "--ids", "-1")
    assert not (tmp_path / "keys").exists()


# ---------------------------------------------------------------------------------------- node

@pytest.fixture
def world(tmp_path, monkeypatch):
    """A dataset layout (file names only: nothing here is read) and keys; no detector, no Zenoh."""
    data = tmp_path / "data"
    for scenario in ("town_a", "town_b"):
        for cav in (10, 11):
            folder = data / "test" / scenario / str(cav)
            folder.mkdir(parents=True)
            for suffix in (".pcd", ".yaml"):
                (folder / f"000068{suffix}").write_bytes(b"")
    generate_keys([10, 11], tmp_path / "keys")

    def opened(*args, **kwargs):
        raise AssertionError("bad input must fail before the detector loads or a Zenoh session opens")
    monkeypatch.setattr(nodes, "load_detector", opened)
    monkeypatch.setattr(nodes, "Transport", opened)
    monkeypatch.setattr(transport.zenoh, "open", opened)
    return tmp_path


def _receiver(w: Path, **over) -> list[str]:
    flags = {"--data": str(w / "data"), "--scenario": "town_a", "--cav": "10",
             "--trust": str(w / "keys" / "trust"), "--out": str(w / "run"), **over}
    return ["node", "receiver"] + [x for k, v in flags.items() for x in (k, v)]


def _sender(w: Path, **over) -> list[str]:
    flags = {"--data": str(w / "data"), "--scenario": "town_a", "--cav": "11",
             "--key": str(w / "keys" / "11.key"), **over}
    return ["node", "sender"] + [x for k, v in flags.items() for x in (k, v)]


@pytest.mark.parametrize("role", [_receiver, _sender])
@pytest.mark.parametrize("flag, value, needles", [
    ("--scenario", "town_z", ["--scenario", "town_z", "town_a, town_b"]),
    ("--cav", "99", ["--cav", "99", "10, 11"]),
    ("--data", "{w}/absent", ["--data", "{w}/absent", "no such folder"]),
    ("--data", "{w}/keys/10.key", ["--data", "{w}/keys/10.key", "is a file"]),
    ("--split", "validate", ["--split", "validate", "splits: test"]),
    ("--frames", "0", ["--frames", "0"]),
    ("--connect", "tcp/10.1.2.3:7447", ["--connect tcp/10.1.2.3:7447", "--allow-remote"]),
    ("--listen", "tcp/0.0.0.0:7447", ["--listen tcp/0.0.0.0:7447", "--allow-remote"]),
])
def test_node_common_flags(world, capsys, role, flag, value, needles):
    fmt = lambda s: s.format(w=world)  # noqa: E731
    assert main(role(world, **{flag: fmt(value)})) == 2
    _one_error(capsys, "node", *map(fmt, needles))
    assert not (world / "run").exists()


def test_receiver_trust_missing(world, capsys):
    assert main(_receiver(world, **{"--trust": str(world / "nowhere")})) == 2
    _one_error(capsys, "node", "--trust", str(world / "nowhere"), "no such folder")


def test_receiver_trust_without_pem(world, capsys):
    empty = world / "empty_trust"
    empty.mkdir()
    (empty / "README").write_text("keys go here\n")
    assert main(_receiver(world, **{"--trust": str(empty)})) == 2
    _one_error(capsys, "node", "--trust", str(empty), "no .pem", "README")


def test_receiver_trust_is_a_file(world, capsys):
    pem = world / "keys" / "trust" / "11.pem"
    assert main(_receiver(world, **{"--trust": str(pem)})) == 2
    _one_error(capsys, "node", "--trust", str(pem), "is a file")


def test_receiver_does_not_replace_an_earlier_run(world, capsys):
    (world / "run" / "predictions").mkdir(parents=True)
    (world / "run" / "stats.jsonl").write_text('{"frame": "000068"}\n')
    before = _snapshot(world / "run")
    assert main(_receiver(world)) == 2
    _one_error(capsys, "node", "stats.jsonl", "--overwrite")
    assert _snapshot(world / "run") == before


def test_receiver_out_is_a_file(world, capsys):
    out = world / "run.txt"
    out.write_bytes(b"results")
    assert main(_receiver(world, **{"--out": str(out)})) == 2
    _one_error(capsys, "node", "--out", str(out), "is a file")
    assert out.read_bytes() == b"results"


@pytest.mark.parametrize("case, needle", [
    ("absent", "no such file"),
    ("folder", "is a folder"),
    ("garbage", "not an unencrypted ECDSA P-256 private key PEM"),
    ("public", "is a public key"),
])
def test_sender_bad_key(world, capsys, case, needle):
    key = {"absent": world / "keys" / "12.key", "folder": world / "keys" / "trust",
           "garbage": world / "data" / "test" / "town_a" / "11" / "000068.yaml",
           "public": world / "keys" / "trust" / "11.pem"}[case]
    assert main(_sender(world, **{"--key": str(key)})) == 2
    _one_error(capsys, "node", "--key", str(key), needle)


def test_sender_bad_rate(world, capsys):
    assert main(_sender(world, **{"--rate": "0"})) == 2
    _one_error(capsys, "node", "--rate", "0")


@pytest.mark.parametrize("flag, value", [("--rate", "-1"), ("--rate", "inf"), ("--reuse-ms", "-5"),
                                         ("--reuse-ms", "nan")])
def test_receiver_bad_rate_or_reuse(world, capsys, flag, value):
    assert main(_receiver(world, **{flag: value})) == 2
    _one_error(capsys, "node", f"{flag} {value}")
    assert not (world / "run").exists()


@pytest.mark.parametrize("value, needles", [("high", ["--select high", "select=SCORE"]),
                                            ("1.5:2", ["--select 1.5:2", "[0, 1]"]),
                                            ("0.2:99", ["--select 0.2:99", "0-16 cells"])])
def test_sender_bad_select(world, capsys, value, needles):
    assert main(_sender(world, **{"--select": value})) == 2
    _one_error(capsys, "node", *needles)
