"""``poet-coordinator`` start-up: configuration, refusals, and the listen endpoint."""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from peers import Peer

from coordinator import cli as coordinator_cli
from coordinator.config import SETTINGS, ConfigError, PoetConfig, build_config, load_toml
from coordinator.security import SecretSource, worker_command
from coordinator.status import format_status, status
from coordinator.storage import RunStore
from poet_zenoh.testing import free_endpoint
from protocol.processes import package_version
from protocol.transport import SessionOptions, TlsFiles
from worker.rollouts.rollout import rollout_fingerprint


def _run(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "POET_CACHE_DIR": str(cwd / "cache")}
    return subprocess.run(
        [sys.executable, "-m", "coordinator", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        env=env,
        timeout=120,
    )


def test_paper_preset_is_the_paper() -> None:
    paper = build_config("paper", {}, {})
    assert paper == PoetConfig()
    assert (paper.es.population, paper.capacity, paper.max_children, paper.max_admitted) == (512, 20, 512, 1)
    assert (paper.repro_threshold, paper.mc_lower, paper.mc_upper) == (200, 50, 300)
    assert (paper.mutate_interval, paper.transfer_interval, paper.novelty_k) == (200, 25, 5)
    assert (paper.es.learning_rate, paper.es.sigma, paper.es.l2_coeff) == (0.01, 0.1, 0.01)
    # The paper's multi-obstacle experiments: gaps, roughness and stumps, no stairs.
    assert (paper.obstacles, paper.mutated_types) == ("roughness,stump,gap", "some")


def test_default_preset_has_the_papers_obstacles_and_mutation() -> None:
    default = build_config("default", {}, {})
    assert (default.obstacles, default.mutated_types) == ("roughness,stump,gap", "some")
    assert build_config("default", {}, {"mutated_types": "all"}).mutated_types == "all"


def test_flags_override_toml_override_preset(tmp_path: Path) -> None:
    toml = tmp_path / "run.toml"
    toml.write_text('preset = "paper"\npopulation = 64\nmc-lower = 25\n')
    config = build_config(None, load_toml(toml), {"population": 32, "capacity": None})
    assert (config.es.population, config.mc_lower, config.capacity) == (32, 25.0, 20)


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"population": 7}, "--population: must be even"),
        ({"obstacles": "stump,lava"}, "lava"),
        ({"mc_lower": 300.0, "mc_upper": 50.0}, "--mc-lower"),
        ({"capacity": 0}, "--capacity"),
        ({"sigma_decay": 1.5}, "--sigma-decay"),
        ({"population": "many"}, "--population: expected int"),
        ({"mutated_types": "most"}, "--mutated-types: must be one of some, all, got 'most'"),
        ({"population": 2**21}, re.escape("--population: must be in [2, 1,048,576], got 2,097,152")),
        ({"max_steps": 100_001}, re.escape("--max-steps: must be in [1, 100,000], got 100,001")),
        ({"capacity": 2**31}, re.escape("--capacity: must be in [1, 2,147,483,647]")),
        (
            {"noise_seed": 2**64},
            re.escape("--noise-seed: must be in [0, 18,446,744,073,709,551,615], got 18,446,"),
        ),
        ({"seed": -1}, re.escape("--seed: must be in [0, 18,446,744,073,709,551,615], got -1")),
        ({"max_children": -1}, re.escape("--max-children: must be in [0, 2,147,483,647], got -1")),
    ],
)
def test_bad_settings_name_the_flag(settings: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        build_config("default", {}, settings)


def test_bad_toml_is_refused(tmp_path: Path) -> None:
    toml = tmp_path / "run.toml"
    toml.write_text("populaton = 5\n")
    with pytest.raises(ConfigError, match="unknown setting.*populaton"):
        load_toml(toml)
    toml.write_text("population = [\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_toml(toml)


def test_taken_endpoint_exits_before_touching_the_database(tmp_path: Path) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        result = _run(
            "--db",
            "run.sqlite",
            "--listen",
            f"tcp/127.0.0.1:{port}",
            "--local-workers",
            "0",
            "--noise-size",
            "65536",
            cwd=tmp_path,
        )
    assert result.returncode == 1
    assert (
        f"cannot listen on tcp/127.0.0.1:{port}: the address is in use (is another coordinator running?"
        in (result.stderr)
    )
    assert len(result.stderr.splitlines()) == 1 and ".rs" not in result.stderr  # no Rust source paths
    assert not (tmp_path / "run.sqlite").exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--listen", "tcp/127.0.0.1"], "not of the form tcp/HOST:PORT"),
        (["--listen", "tcp/127.0.0.1:7447", "--local-workers", "-1"], "--local-workers"),
        (["--listen", "tcp/127.0.0.1:7447", "--namespace", "a b"], "namespace"),
        (["--listen", "tcp/127.0.0.1:7447", "--population", "9"], "--population: must be even"),
        (["--listen", "tcp/127.0.0.1:7447", "--mutated-types", "every"], "--mutated-types: must be one of"),
        (
            ["--listen", "tcp/127.0.0.1:7447", "--population", str(10**23)],
            "--population: must be in [2, 1,048,576]",
        ),
        (["--listen", "tcp/127.0.0.1:7447", "--noise-seed", str(2**64)], "--noise-seed: must be in"),
        (["--listen", "tcp/127.0.0.1:7447", "--metrics-dir", ""], "--metrics-dir: an empty path"),
        (["--listen", "tcp/127.0.0.1:7447", "--cache-dir", ""], "--cache-dir: an empty path"),
    ],
)
def test_bad_arguments_exit_2_without_a_database(tmp_path: Path, args: list[str], message: str) -> None:
    result = _run("--db", "run.sqlite", *args, cwd=tmp_path)
    assert result.returncode == 2
    assert message in result.stderr
    assert not (tmp_path / "run.sqlite").exists()


def test_resumed_settings_layer_on_the_stored_config_not_on_a_preset() -> None:
    stored = build_config("paper", {}, {})
    resumed = build_config(None, {}, {"transfer_interval": 10}, base=stored)
    assert resumed.es.population == 512 and resumed.transfer_interval == 10
    assert build_config("default", {}, {}, base=stored).es.population == 96


def test_obstacle_order_is_canonical_and_es_settings_are_checked_up_front() -> None:
    assert build_config("default", {}, {"obstacles": "gap, stump"}).obstacles == "stump,gap"
    with pytest.raises(ConfigError, match="--obstacles"):
        build_config("default", {}, {"obstacles": "stump,,gap"})
    with pytest.raises(ConfigError, match="--sigma-floor: must be a finite number > 0, got 0.0"):
        build_config("default", {}, {"sigma_floor": 0.0})
    with pytest.raises(ConfigError, match="--noise-size"):
        build_config("default", {}, {"noise_size": 2**33})


def test_preset_in_toml_and_on_the_command_line(tmp_path: Path) -> None:
    toml = tmp_path / "run.toml"
    toml.write_text('preset = "default"\n')
    assert build_config("paper", load_toml(toml), {}).es.population == 512


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--listen", "tls/127.0.0.1:7447"], "a tls/ endpoint needs --tls-cert and --tls-key"),
        (["--verify-fraction", "2"], "--verify-fraction: must be in [0, 1]"),
        (["--max-workers", "0"], "--max-workers: must be in [1, 100000]"),
        # a lease shorter than a worker's batch (~5 s) would run out under every batch
        (["--lease-s", "9.5"], "--lease-s: must be at least 10"),
        (["--insecure", "--secret-file", "s"], "--insecure and --secret-file: choose one"),
        (["--secret-file", "missing.secret"], "missing.secret: no such file"),
        (["--zenoh-config", "mode.json5"], 'mode.json5: it sets mode to "peer", which poet sets to "router"'),
        (["--tls-key", "k.pem"], "--tls-cert and --tls-key go together"),
    ],
)
def test_bad_security_arguments_exit_2_without_a_database(
    tmp_path: Path, args: list[str], message: str
) -> None:
    (tmp_path / "mode.json5").write_text('{ mode: "peer" }')
    result = _run("--db", "run.sqlite", "--local-workers", "0", *args, cwd=tmp_path)
    assert result.returncode == 2, result.stderr
    assert message in result.stderr and "Traceback" not in result.stderr
    assert not (tmp_path / "run.sqlite").exists() and not (tmp_path / "run.sqlite.secret").exists()


def test_a_secret_mounted_by_an_orchestrator_is_named_in_the_workers_command(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """$POET_SECRET_FILE (a container's mounted secret): workers beside it find the file at that path."""
    mounted = tmp_path / "poet-secret"
    mounted.write_text("a" * 64 + "\n")
    monkeypatch.delenv("POET_SECRET", raising=False)
    monkeypatch.setenv("POET_SECRET_FILE", str(mounted))
    source = SecretSource.choose(tmp_path / "run.sqlite", None, insecure=False)
    assert (source.secret, source.path, source.created) == ("a" * 64, mounted, False)
    command = worker_command("tcp/coordinator:7447", "poet/default", source, TlsFiles(None, None, None))
    assert command == f"poet-worker --connect tcp/coordinator:7447 --secret-file {mounted}"
    monkeypatch.setenv("POET_SECRET", "b" * 64)  # the secret itself: no file to name
    assert SecretSource.choose(tmp_path / "run.sqlite", None, insecure=False).path is None


def test_a_new_run_gets_a_private_secret_and_says_how_workers_join(tmp_path: Path) -> None:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    common = ["--db", "run.sqlite", "--listen", f"tcp/127.0.0.1:{port}", "--local-workers", "0"]
    first = _run(*common, "--iterations", "0", "--noise-size", "65536", cwd=tmp_path)
    assert first.returncode == 0, first.stderr
    secret = tmp_path / "run.sqlite.secret"
    assert secret.stat().st_mode & 0o777 == 0o600 and len(secret.read_text().strip()) == 64
    command = f"poet-worker --connect tcp/127.0.0.1:{port} --secret-file {secret.resolve()}"
    assert command in first.stderr and "a new secret for this run" in first.stderr
    before = secret.read_text()
    resumed = _run(*common, "--iterations", "0", cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    assert secret.read_text() == before and "a new secret" not in resumed.stderr


def test_a_resumed_run_reads_its_bans(tmp_path: Path) -> None:
    common = ["--db", "run.sqlite", "--listen", free_endpoint(), "--local-workers", "0", "--iterations", "0"]
    common += ["--noise-size", "65536"]
    assert _run(*common, cwd=tmp_path).returncode == 0
    store = RunStore.open(tmp_path / "run.sqlite")
    store.record_bans([{"worker_id": "w-1", "host": "h", "reason": "its result differs", "at": 1.0}])
    store.close()
    resumed = _run(*common, cwd=tmp_path)
    assert resumed.returncode == 0 and "Traceback" not in resumed.stderr, resumed.stderr


def test_a_run_stored_before_mutated_types_is_resumed_only_with_override_config(tmp_path: Path) -> None:
    """A database whose config predates --mutated-types was made under other rules (mutation by
    gene, raw novelty, Adam child proposals): resuming it as if nothing changed is refused, in
    one line, with the database untouched; --override-config goes on and records the new key."""
    common = ["--db", "run.sqlite", "--listen", free_endpoint(), "--local-workers", "0", "--iterations", "0"]
    common += ["--noise-size", "65536"]
    assert _run(*common, cwd=tmp_path).returncode == 0
    store = RunStore.open(tmp_path / "run.sqlite")
    stored = json.loads(store.config_json)
    del stored["mutated_types"]
    store.db["meta"].upsert({"key": "config", "value": json.dumps(stored)}, pk="key")
    store.close()
    before = (tmp_path / "run.sqlite").read_bytes()
    refused = _run(*common, cwd=tmp_path)
    assert refused.returncode == 2, refused.stderr
    (line,) = [line for line in refused.stderr.splitlines() if line.startswith("poet-coordinator:")]
    assert "made by an earlier version (before --mutated-types" in line and "--override-config" in line
    assert "Traceback" not in refused.stderr and (tmp_path / "run.sqlite").read_bytes() == before
    resumed = _run(*common, "--override-config", cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    assert _run(*common, cwd=tmp_path).returncode == 0  # the new key is stored now


def test_a_run_stored_before_transfer_existed_resumes_as_on_unchanged(tmp_path: Path) -> None:
    """Runs made before --transfer all transferred: their config reads as "on" and they resume
    without --override-config, the stored config left as it was."""
    common = ["--db", "run.sqlite", "--listen", free_endpoint(), "--local-workers", "0", "--iterations", "0"]
    common += ["--noise-size", "65536"]
    assert _run(*common, cwd=tmp_path).returncode == 0
    store = RunStore.open(tmp_path / "run.sqlite")
    stored = json.loads(store.config_json)
    assert stored["transfer"] == "on"
    del stored["transfer"]
    old_json = json.dumps(stored)
    store.db["meta"].upsert({"key": "config", "value": old_json}, pk="key")
    store.close()
    assert PoetConfig.from_json(old_json).transfer is True
    resumed = _run(*common, cwd=tmp_path)
    assert resumed.returncode == 0 and "Traceback" not in resumed.stderr, resumed.stderr
    store = RunStore.open(tmp_path / "run.sqlite", readonly=True)
    assert store.config_json == old_json
    store.close()
    refused = _run(*common, "--transfer", "off", cwd=tmp_path)  # a different run: refused as any change
    assert refused.returncode == 2 and "--transfer: 'on' -> 'off'" in refused.stderr, refused.stderr


def test_transfer_takes_on_or_off() -> None:
    assert build_config(None, {}, {"transfer": "off"}).transfer is False
    with pytest.raises(ConfigError, match="--transfer: must be one of on, off, got 'sometimes'"):
        build_config(None, {}, {"transfer": "sometimes"})


def test_without_local_workers_the_runs_fingerprint_is_this_machines_and_kept(tmp_path: Path) -> None:
    """No remote worker decides the fingerprint (issue 26): a made-up one is refused for good at
    once, naming both values, while a worker computing as this machine does is admitted; the run
    keeps it (``poet status`` shows it), and a resume told another one is refused."""
    listen, namespace = free_endpoint(), "poet/test-fingerprint"
    env = {**os.environ, "POET_CACHE_DIR": str(tmp_path / "cache")}
    command = [sys.executable, "-m", "coordinator", "--db", "run.sqlite", "--listen", listen]
    command += ["--local-workers", "0", "--namespace", namespace, "--noise-size", "65536"]
    proc = subprocess.Popen(command, cwd=tmp_path, env=env, stderr=subprocess.PIPE, text=True)
    try:
        for line in proc.stderr:
            if "workers on other machines join with" in line:
                break
        ours = rollout_fingerprint()
        secret = (tmp_path / "run.sqlite.secret").read_text().strip()
        with Peer(listen, SessionOptions(secret), namespace) as peer:
            liar = peer.hello("liar", package_version(), fingerprint="f" * 32)
            assert not liar.accepted and liar.final and f"worker {'f' * 32}, this run {ours}" in liar.reason
            assert peer.hello("honest", package_version(), fingerprint=ours).accepted
        report = status(tmp_path / "run.sqlite")
        assert report["rollout_fingerprint"] == ours and report["running"]
        assert f"rollout fingerprint: {ours}" in format_status(report)
    finally:
        proc.terminate()
        proc.communicate(timeout=30)
    assert not status(tmp_path / "run.sqlite")["running"]  # its lock went with it, at once
    other = _run(
        "--db",
        "run.sqlite",
        "--listen",
        listen,
        "--local-workers",
        "0",
        "--fingerprint",
        "e" * 32,
        cwd=tmp_path,
    )
    assert other.returncode == 2 and f"adopted {ours}" in other.stderr and "Traceback" not in other.stderr


@pytest.mark.parametrize("value", ["abc", "E" * 32, "g" * 32])
def test_a_malformed_fingerprint_is_refused(tmp_path: Path, value: str) -> None:
    done = _run("--db", "run.sqlite", "--fingerprint", value, cwd=tmp_path)
    assert done.returncode == 2 and "--fingerprint" in done.stderr and "32 lowercase hex" in done.stderr
    assert not (tmp_path / "run.sqlite").exists()


def test_every_setting_is_a_flag_with_its_help_and_readme_shows_them_all() -> None:
    """One home for a setting's help (coordinator/config.py): the parser's flags and README's table
    are made from it (a README edited by hand, or a setting added, fails here)."""
    actions = {action.dest: action for action in coordinator_cli.parser()._actions}
    for setting in SETTINGS:
        assert (
            actions[setting.name].help == setting.help
            and setting.flag in actions[setting.name].option_strings
        )
    root = Path(__file__).resolve().parent.parent
    check = subprocess.run(
        [sys.executable, str(root / "tools" / "readme_tables.py"), "--check"], capture_output=True, text=True
    )
    assert check.returncode == 0, check.stderr
