"""The front-end on Dask (issue 15 item 6) gives the same bytes as the process pool and the
serial path: the sample survey's measurements through `tunnelgraph frontend` on every executor
(a LocalCluster made by us, an existing scheduler given by --scheduler), the media extraction
of a rendered survey on every executor; a scheduler that does not answer is one clear error."""

from __future__ import annotations

import shutil
import socket
from pathlib import Path

import numpy as np
import pytest

from tunnelgraph.cli import main
from tunnelgraph.config import parse_config
from tunnelgraph.errors import ConfigError
from tunnelgraph.frontend.distributed import (
    ExecutorSettings,
    SchedulerError,
    check_scheduler,
    executor,
    run_ordered,
)

from conftest import ROOT, SAMPLE

# 64-frame chunks: the 301-frame sample is 5 chunks, so 2 workers really split the work (and
# get chunks of unequal cost in a different order than the serial path takes them).
CHUNKS = "tracking: {chunk_frames: 64}"


def _square_minus(x: int) -> tuple[int, float]:
    """A job whose result shows its input (module level, so that workers can unpickle it)."""
    return x, float(x) ** 2 - 0.1


def _blas_threads(_: int) -> list[int]:
    """The thread counts of the BLAS libraries loaded in the process that runs this job."""
    import numpy  # noqa: F401  (loads numpy's BLAS)
    from threadpoolctl import threadpool_info

    return [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"]


def _fails(x: int) -> int:
    raise ValueError(f"job {x} failed")


def _free_port() -> int:
    """A loopback port that nothing listens on (bound, then released)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def cluster():
    """A Dask cluster started by the test, standing for an existing one (2 workers)."""
    from distributed import LocalCluster

    with LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0"
    ) as c:
        yield c


def _frontend(tmp_path: Path, name: str, section: str, *extra: str) -> bytes:
    """measurements.npz of `tunnelgraph frontend` on a copy of the sample with this
    `frontend:` section."""
    root = tmp_path / name / "survey"
    shutil.copytree(SAMPLE, root)
    cfg = tmp_path / name / "c.yaml"
    cfg.write_text(f"frontend: {{{section}}}\n")
    assert main(["frontend", str(cfg), "--survey", str(root), "-q", *extra]) == 0
    return (root / "frontend" / "measurements.npz").read_bytes()


@pytest.fixture(scope="module")
def serial_npz(tmp_path_factory):
    return _frontend(tmp_path_factory.mktemp("serial"), "serial", f"workers: 1, {CHUNKS}")


@pytest.fixture(scope="module")
def processes_npz(tmp_path_factory):
    return _frontend(tmp_path_factory.mktemp("proc"), "proc", f"workers: 2, {CHUNKS}")


# --- the executor itself -------------------------------------------------------------------------


@pytest.mark.parametrize(
    "settings",
    [
        ExecutorSettings("serial", 1),
        ExecutorSettings("processes", 2),
        ExecutorSettings("dask", 1),
    ],
    ids=["serial", "processes", "dask"],
)
def test_every_executor_returns_the_results_in_job_order(settings):
    jobs = list(range(7))
    seen: list[int] = []
    out = run_ordered(settings, _square_minus, jobs, seen.append)
    assert out == [(x, float(x) ** 2 - 0.1) for x in jobs]
    assert seen == jobs  # progress in job order, once per job


def test_pool_workers_run_one_blas_thread_each():
    """Forked workers would inherit the parent's BLAS pool (a thread per core) and
    oversubscribe the cores (2 workers on 2 cores: 16 frames/s against 39, session 37)."""
    out = run_ordered(ExecutorSettings("processes", 2), _blas_threads, list(range(4)))
    assert all(counts and set(counts) == {1} for counts in out), out


def test_an_error_in_a_dask_task_reaches_the_caller():
    with (
        pytest.raises(ValueError, match="job 0 failed"),
        executor(ExecutorSettings("dask", 1)) as ex,
    ):
        list(ex.map(_fails, [0, 1]))


def test_a_scheduler_address_means_dask():
    assert ExecutorSettings("processes", 2, "tcp://127.0.0.1:1").mode == "dask"
    assert ExecutorSettings("processes", 2).mode == "processes"


def test_the_config_takes_the_executor_and_checks_the_address():
    fe = parse_config({"frontend": {"executor": "dask", "scheduler": "tcp://h:8786"}}).frontend
    assert (fe.executor, fe.scheduler) == ("dask", "tcp://h:8786")
    assert parse_config({}).frontend.executor == "processes"
    with pytest.raises(ConfigError):
        parse_config({"frontend": {"scheduler": "h:8786"}})  # no protocol
    with pytest.raises(ConfigError):
        parse_config({"frontend": {"executor": "threads"}})


# --- a scheduler that does not answer ------------------------------------------------------------


def test_unreachable_scheduler_is_one_clear_error(tmp_path, capsys):
    """A closed port: exit 2 and one line naming the address, before the survey is read (the
    survey folder given does not even exist, and no front-end output appears)."""
    addr = f"tcp://127.0.0.1:{_free_port()}"
    with pytest.raises(SchedulerError, match=addr):
        check_scheduler(ExecutorSettings("dask", 1, addr, connect_timeout_s=1.0))
    cfg = tmp_path / "c.yaml"
    cfg.write_text("frontend: {scheduler_timeout_s: 1.0}\n")
    survey = tmp_path / "no_survey_here"
    assert main(["frontend", str(cfg), "--survey", str(survey), "--scheduler", addr, "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and addr in err[0] and "Dask scheduler" in err[0], err
    assert not survey.exists()


def test_run_checks_the_scheduler_before_simulating(tmp_path, capsys):
    addr = f"tcp://127.0.0.1:{_free_port()}"
    cfg = tmp_path / "c.yaml"
    cfg.write_text((ROOT / "configs" / "sim" / "tiny.yaml").read_text())
    cfg.write_text(cfg.read_text() + "\nfrontend: {scheduler_timeout_s: 1.0}\n")
    out = tmp_path / "run"
    assert main(["run", str(cfg), "--out", str(out), "--scheduler", addr, "-q"]) == 2
    assert addr in capsys.readouterr().err
    assert not out.exists()  # nothing simulated or written


def test_a_malformed_scheduler_address_is_refused(tmp_path, capsys):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("{}\n")
    assert main(["frontend", str(cfg), "--survey", str(tmp_path), "--scheduler", "nohost"]) == 2
    assert "nohost" in capsys.readouterr().err


# --- the sample survey's measurements, byte for byte ---------------------------------------------


@pytest.mark.slow  # the sample's front-end twice (serial, processes) and on a LocalCluster
def test_dask_localcluster_measurements_are_the_same_bytes(tmp_path, serial_npz, processes_npz):
    assert processes_npz == serial_npz
    dask_npz = _frontend(tmp_path, "dask", f"workers: 2, executor: dask, {CHUNKS}")
    assert dask_npz == serial_npz


@pytest.mark.slow  # the sample's front-end on the test's cluster
def test_existing_scheduler_measurements_are_the_same_bytes(tmp_path, cluster, serial_npz):
    npz = _frontend(
        tmp_path, "sched", f"workers: 1, {CHUNKS}", "--scheduler", cluster.scheduler_address
    )
    assert npz == serial_npz
    # the scheduler is not ours: still up, with both its workers, after the front-end
    from distributed import Client

    with Client(cluster.scheduler_address, timeout=10, set_as_default=False) as c:
        assert len(c.scheduler_info()["workers"]) == 2
        assert c.submit(_square_minus, 3).result() == (3, 8.9)


# --- media extraction ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    root = tmp_path_factory.mktemp("rendered") / "survey"
    assert (
        main(["simulate", str(ROOT / "configs/sim/tiny_rendered.yaml"), "--out", str(root), "-q"])
        == 0
    )
    return root


def _frames_arrays(ex) -> dict[str, np.ndarray]:
    f = ex.frames
    keys = ("laser_on", "p_px", "p_offsets", "q_px", "q_offsets", "lm_frame", "lm_id", "lm_corners")
    out = {k: np.asarray(getattr(f, k)) for k in keys}
    out["counts_p"] = ex.counts["measurement"]
    out["counts_q"] = ex.counts["registration"]
    out["on_q"] = ex.laser_on_registration
    out["shift"] = np.array([ex.offset_frames, ex.offset_s])
    return out


@pytest.mark.slow  # renders the tiny survey (~45 s) and extracts its frames three times
def test_media_extraction_on_dask_is_the_same(rendered, cluster):
    from tunnelgraph.config import load_config
    from tunnelgraph.frontend.media import extract_media
    from tunnelgraph.io.survey import load_survey

    s = load_survey(rendered)
    m = load_config(ROOT / "configs/sim/tiny_rendered.yaml").frontend.media
    ref = _frames_arrays(extract_media(s, m, 1, parallel=ExecutorSettings("serial", 1)))
    assert ref["p_px"].size and ref["lm_id"].size  # something was extracted
    for settings in (
        ExecutorSettings("processes", 2),
        ExecutorSettings("dask", 1, cluster.scheduler_address),
    ):
        got = _frames_arrays(extract_media(s, m, 2, parallel=settings))
        assert got.keys() == ref.keys()
        for k in ref:
            assert got[k].dtype == ref[k].dtype and got[k].tobytes() == ref[k].tobytes(), (
                settings.mode,
                k,
            )
