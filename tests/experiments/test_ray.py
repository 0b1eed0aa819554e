"""The Ray launcher (issue 17) on a real two-node Ray cluster started by the test itself.

The cluster: a head node and a worker node, each ``ray start`` with ``--num-cpus 1``, every
Ray process on the loopback. Ray rewrites ``127.0.0.1`` to this machine's network address
(it assumes a cluster spans machines) unless ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``, which
only the head may set; so the head is ``--node-ip-address 127.0.0.1`` with it, and the worker
reaches it, and is known, as ``::ffff:127.0.0.1`` (the same loopback address, written so that
Ray leaves it alone). Usage statistics are off, the dashboard is off, a random token (Ray's
token authentication) is in the test's own temp dir, and every Ray process is in the process
group of the ``ray start`` that made it: the teardown kills those two groups, never anything
else (``ray stop`` would kill every Ray process on the machine).

The multiruns are ``pimbot-rl train -m ... hydra/launcher=ray`` subprocesses on tiny configs.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from pimbot_rl.experiments import launch
from pimbot_rl.experiments.aggregate import collect
from pimbot_rl.utils import pid_alive

needs_ray = pytest.mark.skipif(
    not launch.launcher_available("ray"),
    reason="ray is not installed (the Ray extra: pip install 'pimbot-rl[ray]')",
)

RAY = str(Path(sys.executable).with_name("ray"))
TINY = ["n_seeds=1", "eval_every=100", "n_eval=2", "progress=false", "threads=1"]
WORKER_RESOURCE = "worker_node"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Cluster:
    """A head and a worker node on this machine; ``address`` is the head's GCS."""

    def __init__(self) -> None:
        # a short path: Ray's unix sockets live under it (at most 107 characters)
        self.temp_dir = Path(tempfile.mkdtemp(prefix="ray", dir="/tmp"))
        token = self.temp_dir / "token"
        token.write_text(secrets.token_hex(32) + "\n")
        self.port = _free_port()
        self.address = f"127.0.0.1:{self.port}"
        self.env = dict(
            os.environ,
            OMP_NUM_THREADS="1",
            MKL_NUM_THREADS="1",
            WANDB_MODE="offline",
            RAY_USAGE_STATS_ENABLED="0",
            RAY_AUTH_TOKEN_PATH=str(token),
            RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0",  # keep 127.0.0.1 (head and driver)
        )
        self.groups: list[int] = []
        common = ["--num-cpus", "1", "--disable-usage-stats", "--object-store-memory", str(100 * 2**20)]
        self._start(
            [
                *("start", "--head", "--node-ip-address", "127.0.0.1", "--port", str(self.port)),
                *("--include-dashboard=false", "--temp-dir", str(self.temp_dir), *common),
            ],
            self.env,
        )
        self.head_group = self.groups[-1]
        self._start(
            [
                *("start", "--address", f"[::ffff:127.0.0.1]:{self.port}"),
                *("--node-ip-address", "::ffff:127.0.0.1", "--resources", json.dumps({WORKER_RESOURCE: 1})),
                *common,
            ],
            dict(self.env, RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="1"),  # a worker node must have it on
        )
        self.worker_group = self.groups[-1]
        self.worker_raylet, self.worker_node_id = self._raylet(self.worker_group)
        self.head_node_id = self._raylet(self.head_group)[1]

    def _start(self, args: list[str], env: dict) -> None:
        proc = subprocess.Popen(
            [RAY, *args],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            start_new_session=True,  # its daemons stay in this process group
        )
        self.groups.append(proc.pid)
        out, _ = proc.communicate(timeout=180)
        assert proc.returncode == 0, out[-3000:]

    @staticmethod
    def _raylet(group: int) -> tuple[int, str]:
        """(pid, node id) of the raylet in process group ``group``."""
        for pid in os.listdir("/proc"):
            try:
                if not pid.isdigit() or os.getpgid(int(pid)) != group:
                    continue
                argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
            except (OSError, ProcessLookupError):
                continue
            if argv and argv[0].endswith(b"/raylet"):
                node = next(a for a in argv if a.startswith(b"--node_id="))
                return int(pid), node.split(b"=", 1)[1].decode()
        raise AssertionError(f"no raylet in process group {group}")

    def stop(self) -> None:
        for group in self.groups:
            try:
                os.killpg(group, signal.SIGKILL)
            except ProcessLookupError:
                pass
        shutil.rmtree(self.temp_dir, ignore_errors=True)


@pytest.fixture(scope="module")
def cluster():
    c = None
    try:
        c = Cluster()
        yield c
    finally:
        if c is not None:
            c.stop()


def train(cluster: Cluster, *args: str, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "pimbot_rl.cli", "train", *args],
        cwd=cwd,
        env=cluster.env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@needs_ray
def test_a_multirun_on_two_ray_nodes_runs_jobs_on_both_and_aggregates(cluster, tmp_path, capsys):
    from pimbot_rl.cli import main

    sweep_dir = tmp_path / "sweep"
    args = [
        *("-m", *TINY, "episodes=200", "algorithm.lr_actor=0.001,0.01", "seed=0,1"),
        *("hydra/launcher=ray", f"hydra.launcher.address={cluster.address}", f"hydra.sweep.dir={sweep_dir}"),
    ]
    proc = train(cluster, *args, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    _, runs = collect(sweep_dir)
    assert sorted(r.status for r in runs) == ["complete"] * 4, [(r.path, r.status, r.detail) for r in runs]
    metas = [json.loads((r.path / "meta.json").read_text()) for r in runs]
    assert {m["ray_node_id"] for m in metas} == {cluster.head_node_id, cluster.worker_node_id}
    assert {m["host"] for m in metas} == {socket.gethostname()}
    code = 0
    try:
        main(["aggregate", str(sweep_dir)])
    except SystemExit as exc:
        code = int(exc.code or 0)
    out = capsys.readouterr().out
    assert code == 0 and "4 runs found, 4 complete" in out, out
    # re-launching skips the complete runs (the decision of pimbot_rl.experiments.task, inside each job)
    before = {p: p.read_bytes() for p in sweep_dir.glob("*/eval.csv")}
    proc = train(cluster, *args, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    logs = "".join(log.read_text() for log in sweep_dir.glob("*/*.log"))  # each job's Hydra log
    assert logs.count("already holds a complete run") == 4, proc.stdout[-3000:]
    assert {p: p.read_bytes() for p in sweep_dir.glob("*/eval.csv")} == before


def _wait(predicate, what: str, timeout: float = 180, proc: subprocess.Popen | None = None):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        if proc is not None:
            assert proc.poll() is None, f"the multirun exited (code {proc.returncode}) before {what}"
        time.sleep(0.2)
    pytest.fail(f"timed out waiting for {what}")


def _status(run_dir: Path) -> dict:
    try:
        return json.loads((run_dir / "status.json").read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return {}


@needs_ray
def test_a_job_killed_with_its_ray_node_resumes_on_the_head_bit_identically(cluster, tmp_path, capsys):
    """SIGKILL the worker node's raylet during a job: the multirun reports the job lost; the
    same multirun, re-launched (without the worker-only resource), finishes it on the head
    from its checkpoint, and its eval.csv is the one of an uninterrupted run."""
    sweep_dir = tmp_path / "sweep"
    job = [*TINY, "episodes=1500", "checkpoint_every=100", "seed=5"]
    base = ["-m", *job, "hydra/launcher=ray", f"hydra.launcher.address={cluster.address}"]
    base.append(f"hydra.sweep.dir={sweep_dir}")
    only_worker = f"+hydra.launcher.resources.{WORKER_RESOURCE}=1"
    parent = subprocess.Popen(
        [sys.executable, "-m", "pimbot_rl.cli", "train", *base, only_worker],
        cwd=tmp_path,
        env=cluster.env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:

        def checkpointed():
            for run_dir in sweep_dir.glob("*/"):
                s = _status(run_dir)
                if s.get("status") == "running" and (s.get("episode") or 0) >= 300:
                    return run_dir
            return None

        run_dir = _wait(checkpointed, "the job to pass a checkpoint", proc=parent)
        meta = json.loads((run_dir / "meta.json").read_text())
        assert meta["ray_node_id"] == cluster.worker_node_id
        job_pid = _status(run_dir)["pid"]
        os.kill(cluster.worker_raylet, signal.SIGKILL)
        out, _ = parent.communicate(timeout=240)
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
    assert parent.returncode == 1, out[-3000:]
    lost = [line for line in out.splitlines() if "was lost" in line]
    assert lost, out[-3000:]
    print("the multirun reported:", lost[-1])  # shown with pytest -s
    _wait(lambda: not pid_alive(job_pid), "the job's process to die with its node", timeout=60)
    status = _status(run_dir)
    assert status["status"] == "running" and 0 < status["episode"] < 1500  # what the kill left
    _, runs = collect(sweep_dir)
    assert [r.status for r in runs] == ["killed"]
    # re-launch on the head alone: the job resumes from its checkpoint
    proc = train(cluster, *base, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert _status(run_dir)["status"] == "complete"
    reference = tmp_path / "reference"
    proc = train(cluster, *job, f"run_dir={reference}", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (run_dir / "eval.csv").read_bytes() == (reference / "eval.csv").read_bytes()


@needs_ray
def test_reproduce_dispatches_the_grid_to_the_ray_cluster(cluster, tmp_path):
    out = tmp_path / "grid"
    cmd = [sys.executable, "-m", "pimbot_rl.cli", "reproduce", "--launcher", "ray"]
    cmd += ["--ray-address", cluster.address, "--out", str(out), "--report-dir", str(tmp_path / "report")]
    cmd += ["--rooms", "er_2_1", "--conditions", "none", "--no-defences", "--no-baseline"]
    cmd += ["--episodes", "100", "--seeds", "1", "--algorithm", "lio"]
    proc = subprocess.run(cmd, cwd=tmp_path, env=cluster.env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "[1/1] er_2_1__none: ok" in proc.stdout
    run_dir = out / "runs" / "er_2_1__none"  # the layout of --launcher local
    meta = json.loads((run_dir / "meta.json").read_text())
    assert meta["ray_node_id"] in (cluster.head_node_id, cluster.worker_node_id)
    assert "launcher: ray" in (tmp_path / "report" / "REPORT.md").read_text()
    proc = subprocess.run(cmd, cwd=tmp_path, env=cluster.env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and "[1/1] er_2_1__none: reused" in proc.stdout, proc.stderr[-3000:]


def test_without_ray_the_ray_launcher_is_a_one_line_error(monkeypatch, capsys):
    from pimbot_rl.cli import main

    monkeypatch.setattr(launch, "launcher_available", lambda name: False)
    for argv in (
        ["train", "-m", "seed=0,1", "hydra/launcher=ray"],
        ["reproduce", "--launcher", "ray", "--out", "/nonexistent/x"],  # argparse: usage, then the error
    ):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert "hydra/launcher=ray needs Ray" in err[-1] and "pip install 'pimbot-rl[ray]'" in err[-1], err
        assert argv[0] != "train" or len(err) == 1, err
    with pytest.raises(SystemExit) as exc:
        main(["reproduce", "--ray-address", "127.0.0.1:1", "--out", "/nonexistent/x"])
    assert exc.value.code == 2 and "--ray-address needs --launcher ray" in capsys.readouterr().err


def test_the_ray_plugin_is_found_by_hydra_without_importing_ray():
    code = (
        "import sys; from hydra.core.plugins import Plugins; from hydra.plugins.launcher import Launcher; "
        "names = [c.__module__ + '.' + c.__name__ for c in Plugins.instance().discover(Launcher)]; "
        "assert 'hydra_plugins.pimbot_ray_launcher.ray_launcher.RayLauncher' in names, names; "
        "assert 'ray' not in sys.modules; print('ok')"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "ok" in proc.stdout, proc.stderr[-3000:]
