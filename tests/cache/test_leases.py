"""One writer per store and per run folder: the lease (thinkjepa_cache/lease.py) on its own, then real
concurrent builds (locally and on an S3 API server), concurrent fits, and a stale lease after SIGKILL."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from storeutil import assert_same, contents, sigkill_mid_build
from thinkjepa_cache.infra.lease import Busy, Lease, run_lease, store_lease

pytestmark = pytest.mark.integration

SMALL = ["--dim", "32", "--depth", "2", "--heads", "2", "--no-progress"]


def records(folder: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(Path(folder).glob("*.json"))]


def plant(folder: Path, number: int, **doc) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{number:010d}.json").write_text(json.dumps({"owner": "someone", "command": "thinkjepa-cache build",
                                                            "heartbeat": time.time(), **doc}))


def test_a_held_lease_refuses_a_second_writer_naming_the_holder_and_is_free_after_release(tmp_path):
    target = str(tmp_path / "s.zarr")
    first = store_lease(target)
    with pytest.raises(Busy) as e:
        store_lease(target)
    assert f"pid {os.getpid()} on {socket.gethostname()}" in str(e.value) and "in use by" in str(e.value)
    first.release()
    assert records(tmp_path / "s.zarr.lease")[-1]["released"] is True
    store_lease(target).release()  # free again


def test_one_store_or_run_folder_has_one_lease_whatever_path_names_it(tmp_path):
    """Keyed by the resolved location: a symlink, a `..` detour or a trailing slash reach the same lease."""
    (tmp_path / "real.zarr").mkdir()
    (tmp_path / "link.zarr").symlink_to(tmp_path / "real.zarr")
    (tmp_path / "sub").mkdir()
    first = store_lease(str(tmp_path / "real.zarr"))
    for other in (tmp_path / "link.zarr", tmp_path / "sub" / ".." / "real.zarr", f"{tmp_path / 'real.zarr'}/"):
        with pytest.raises(Busy):
            store_lease(str(other))
    first.release()
    (tmp_path / "run").mkdir()
    (tmp_path / "run-link").symlink_to(tmp_path / "run")
    held = run_lease(tmp_path / "run")
    with pytest.raises(Busy):
        run_lease(tmp_path / "run-link")
    held.release()


def test_a_dead_holder_on_this_host_is_taken_over_at_once(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    folder = tmp_path / "run" / ".lease"
    plant(folder, 7, host=socket.gethostname(), pid=dead.pid, pid_start="1")
    lease = run_lease(tmp_path / "run")
    assert lease.number == 8 and records(folder)[-1]["took_over"] == "someone"
    lease.release()


def test_a_killed_holder_not_yet_reaped_counts_as_dead(tmp_path):
    """A SIGKILLed process stays a zombie until its parent reaps it (a dask nanny may take a while)."""
    import signal

    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        plant(tmp_path / ".lease", 1, host=socket.gethostname(), pid=child.pid)
        with pytest.raises(Busy):
            run_lease(tmp_path)
        os.kill(child.pid, signal.SIGKILL)
        time.sleep(0.2)  # dead, and not waited for: a zombie
        run_lease(tmp_path).release()
    finally:
        child.kill()
        child.wait()


def test_another_hosts_lease_is_stale_only_after_the_heartbeat_bound(tmp_path):
    folder = tmp_path / "s.zarr.lease"
    plant(folder, 1, host="elsewhere", pid=1, heartbeat=time.time())
    with pytest.raises(Busy, match="on elsewhere"):
        Lease(str(folder), "s.zarr", stale_after=60).acquire()
    plant(folder, 2, host="elsewhere", pid=1, heartbeat=time.time() - 61)
    lease = Lease(str(folder), "s.zarr", stale_after=60).acquire()
    assert lease.number == 3
    lease.release()


@pytest.mark.parametrize("where", ["local", "s3"])
def test_of_many_writers_racing_for_a_stale_lease_exactly_one_wins(where, tmp_path, request):
    """The exclusive creation under test: a hard link locally, a conditional put on a real S3 API server."""
    stale = {"owner": "someone", "host": "elsewhere", "pid": 1, "heartbeat": 0}
    if where == "local":
        folder = tmp_path / "s.zarr.lease"
        plant(folder, 1, **stale)
    else:
        import s3fs

        folder = request.getfixturevalue("s3")() + ".lease"
        s3fs.S3FileSystem(skip_instance_cache=True).pipe(folder.removeprefix("s3://") + "/0000000001.json",
                                                         json.dumps(stale).encode())
    start, won, busy = threading.Barrier(8), [], []

    def race():
        start.wait()
        try:
            won.append(Lease(str(folder), "s.zarr", stale_after=60).acquire())
        except Busy:
            busy.append(1)

    threads = [threading.Thread(target=race) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(won) == 1 and len(busy) == 7 and won[0].number == 2
    won[0].release()


def test_a_holder_presumed_dead_is_fenced_off_before_its_next_commit(tmp_path):
    folder = tmp_path / "s.zarr.lease"
    old = Lease(str(folder), "s.zarr", stale_after=0.2, heartbeat=60).acquire()  # its heartbeat will look stale
    time.sleep(0.3)
    new = Lease(str(folder), "s.zarr", stale_after=0.2, heartbeat=60).acquire()
    with pytest.raises(Busy, match="lost the lease"):
        old.check()
    new.check()
    old.release()  # giving back a lost lease leaves the new holder's record alone
    assert not records(folder)[-1].get("released")
    new.release()


def test_the_lease_uses_a_conditional_put_on_s3(s3):
    url = s3()
    first = store_lease(url)
    with pytest.raises(Busy, match="in use by"):
        store_lease(url)
    first.release()
    store_lease(url).release()


# ---- real writers -------------------------------------------------------------------------------------
def _build(sim_root, store, *extra):
    return [sys.executable, "-m", "thinkjepa_cache", "build", "--dataset", "physion-sim", "--root", str(sim_root),
            "--store", str(store), "--models", "tiny", "--no-progress", "--decode-workers", "0", *extra]


def _together(cmds: list[list[str]]) -> list[subprocess.CompletedProcess]:
    procs = [subprocess.Popen(c, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=os.environ.copy())
             for c in cmds]
    return [subprocess.CompletedProcess(p.args, p.wait(), *p.communicate()) for p in procs]


def _one_writer(results) -> None:
    """Both ran to an end; exactly the refused ones say who holds the store, none printed a traceback."""
    assert all(r.returncode in (0, 1) for r in results), [r.stderr[-500:] for r in results]
    assert any(r.returncode == 0 for r in results)
    for r in results:
        assert "Traceback" not in r.stderr
        if r.returncode == 1:
            assert "in use by" in r.stderr and "thinkjepa-cache build" in r.stderr, r.stderr


@pytest.mark.parametrize("where", ["local", "s3"])
def test_two_builds_started_together_on_one_new_store_leave_one_complete_store(where, sim_root, sim_store, tmp_path, request,
                                                                               cache_cli):
    store = tmp_path / "s.zarr" if where == "local" else request.getfixturevalue("s3")()
    _one_writer(_together([_build(sim_root, store), _build(sim_root, store)]))
    code, out, err = cache_cli(*_build(sim_root, store)[3:])  # a rerun, in-process, changes nothing
    assert code == 0 and "0 samples written, 24 already done" in out, err
    assert_same(contents(str(store)), contents(sim_store))


def test_a_build_killed_with_sigkill_leaves_a_stale_lease_that_the_rerun_takes_over(sim_root, sim_store, tmp_path,
                                                                                      cache_cli):
    store = tmp_path / "s.zarr"
    pid = sigkill_mid_build(_build(sim_root, store), store)
    held = records(tmp_path / "s.zarr.lease")[-1]
    assert held["pid"] == pid and not held.get("released")  # SIGKILL gave nothing back
    code, _, err = cache_cli(*_build(sim_root, store)[3:])  # the rerun, in-process
    assert code == 0, err
    assert records(tmp_path / "s.zarr.lease")[-1]["took_over"] == held["owner"]
    assert_same(contents(str(store)), contents(sim_store))


def test_two_fits_into_one_run_folder_never_interleave(tmp_path):
    from thinkjepa_train.data.synthetic import write_synthetic_store

    syn = write_synthetic_store(tmp_path / "syn.zarr")
    run = tmp_path / "run"
    fit = [sys.executable, "-m", "thinkjepa_train", "fit", "--store", str(syn), "--out", str(run), "--resume",
           "--epochs", "2", *SMALL]
    other = [*fit[:-len(SMALL)], "--lr", "3e-4", *SMALL]  # a different config into the same folder
    results = _together([fit, other])
    assert sorted(r.returncode for r in results) == [0, 1], [r.stderr[-400:] for r in results]
    loser = next(r for r in results if r.returncode == 1)
    assert "in use by" in loser.stderr and "Traceback" not in loser.stderr
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    steps = [(r["kind"], r["step"]) for r in rows]
    assert len(steps) == len(set(steps))  # every log row once: one writer
    from thinkjepa_train.config.settings import TrainConfig

    winner_lr = 3e-4 if results[1].returncode == 0 else TrainConfig.defaults()["lr"]
    saved = json.loads((run / "config.json").read_text())["config"]
    last = json.loads((run / "last.json").read_text())["config"]
    assert saved["lr"] == last["lr"] == pytest.approx(winner_lr)  # the winner's run, whole: not a mix of two
    ev = subprocess.run([sys.executable, "-m", "thinkjepa_train", "eval", "--run", str(run)], capture_output=True, text=True)
    assert ev.returncode == 0, ev.stderr
