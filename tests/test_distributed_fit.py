"""Local filters trained on Dask: a LocalCluster of 2 worker processes gives the in-process
filter, survives a worker killed mid-fit, reads a dask array from a file, refuses NaN."""
import os
import signal
import threading
import time

import numpy as np
import pytest

distributed = pytest.importorskip("distributed")

from aopredict import distributed_fit, fit  # noqa: E402
from aopredict.local_fit import fit_local  # noqa: E402
from aopredict.sim import paper_phase_nm  # noqa: E402
from aopredict.sim.loop import AOLoop  # noqa: E402
from aopredict.sim.pupil import Pupil  # noqa: E402


@pytest.fixture(scope="module")
def client():
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as c:
        yield c


def _telemetry(n_across=10, seconds=6.0, seed=3):
    pupil = Pupil(n_across=n_across)
    phase = paper_phase_nm(pupil, seconds, seed=seed)
    noise = AOLoop(lag=2.0, noise_nm=1.51, seed=seed).noise(phase.shape)
    return (phase + noise), pupil.centres_m / pupil.pitch_m


def test_local_cluster_gives_the_in_process_filter(client, monkeypatch):
    w, xy = _telemetry()
    monkeypatch.setattr(distributed_fit, "CHUNK_FRAMES", 700)  # many chunks per row range
    here, s_here = fit_local(w, w.shape[1], order=5, lag=2.0, positions=xy, radius=2.0)
    there, s_there = fit_local(w, w.shape[1], order=5, lag=2.0, positions=xy, radius=2.0,
                               client=client)
    assert s_here["regularization"] == s_there["regularization"]
    assert s_here["prior"] == s_there["prior"]
    scale = np.abs(here.coefficients).max()
    np.testing.assert_allclose(there.coefficients, here.coefficients, rtol=0,
                               atol=1e-7 * scale)
    for a, b in zip(here.neighbours, there.neighbours):
        np.testing.assert_array_equal(a, b)
    # Through fit(), and with a given λ: the same.
    a = fit(w, order=5, lag=2.0, neighbourhood=2.0, positions=xy, regularization=1e-4)
    b = fit(w, order=5, lag=2.0, neighbourhood=2.0, positions=xy, regularization=1e-4,
            client=client)
    np.testing.assert_allclose(b.coefficients, a.coefficients, rtol=0,
                               atol=1e-7 * np.abs(a.coefficients).max())


def test_a_held_out_part_shorter_than_the_history(client):
    """80 frames, order 12: the held-out rows have no core range, only end corrections."""
    w, xy = _telemetry(n_across=6, seconds=0.08, seed=9)
    here = fit(w, order=12, lag=2.0, neighbourhood=1.5, positions=xy)
    there = fit(w, order=12, lag=2.0, neighbourhood=1.5, positions=xy, client=client)
    np.testing.assert_allclose(there.coefficients, here.coefficients, rtol=0,
                               atol=1e-6 * np.abs(here.coefficients).max())


def test_a_worker_killed_mid_fit_changes_nothing(client, monkeypatch):
    w, xy = _telemetry(n_across=14, seconds=12.0, seed=5)
    monkeypatch.setattr(distributed_fit, "CHUNK_FRAMES", 1000)
    reference, _ = fit_local(w, w.shape[1], order=8, lag=2.0, positions=xy, radius=2.0,
                             client=client)
    pids = client.run(os.getpid)
    result, errors = {}, []

    def run():
        try:
            result["filter"] = fit_local(w, w.shape[1], order=8, lag=2.0, positions=xy,
                                         radius=2.0, client=client)[0]
        except Exception as exc:  # reported below
            errors.append(exc)

    thread = threading.Thread(target=run)
    thread.start()
    time.sleep(1.0)
    unfinished = thread.is_alive()
    os.kill(next(iter(pids.values())), signal.SIGKILL)
    thread.join(timeout=300)
    assert unfinished, "the fit ended before the worker was killed: make it longer"
    assert not errors, errors
    np.testing.assert_array_equal(result["filter"].coefficients, reference.coefficients)
    client.wait_for_workers(2, timeout=60)


def test_a_dask_array_read_from_a_file(client, tmp_path):
    w, xy = _telemetry(seed=7)
    path = tmp_path / "telemetry.npy"
    np.save(path, w.astype(np.float32))
    frames = distributed_fit.npy_array(path, chunk_frames=900)
    assert frames.shape == w.shape and len(frames.chunks[0]) > 5
    here = fit(np.load(path), order=4, lag=2.0, neighbourhood=1.5, positions=xy)
    there = fit(frames, order=4, lag=2.0, neighbourhood=1.5, positions=xy, client=client)
    np.testing.assert_allclose(there.coefficients, here.coefficients, rtol=0,
                               atol=1e-7 * np.abs(here.coefficients).max())
    # The file read a chunk's rows at a time, with a LocalCluster by default.
    rows = distributed_fit.NpyFrames(path)
    assert rows.shape == w.shape
    np.testing.assert_array_equal(rows[100:250], np.load(path)[100:250])
    again = fit(rows, order=4, lag=2.0, neighbourhood=1.5, positions=xy, client=client)
    np.testing.assert_allclose(again.coefficients, here.coefficients, rtol=0,
                               atol=1e-7 * np.abs(here.coefficients).max())
    np.save(tmp_path / "ints.npy", np.zeros((10, 3), np.int32))
    with pytest.raises(ValueError, match="float frames"):
        distributed_fit.NpyFrames(tmp_path / "ints.npy")


def test_nan_in_a_chunk_is_refused_with_its_frame(client, tmp_path):
    w, xy = _telemetry(seed=8)
    w[4321, 7] = np.nan
    np.save(tmp_path / "bad.npy", w)
    with pytest.raises(ValueError, match="frame 4321"):
        fit(distributed_fit.npy_array(tmp_path / "bad.npy", chunk_frames=1000), order=3,
            lag=1.0, neighbourhood=1.0, positions=xy, client=client)
    with pytest.raises(ValueError, match="frame 4321"):  # numpy: refused before any task
        fit(w, order=3, lag=1.0, neighbourhood=1.0, positions=xy, client=client)
    with pytest.raises(ValueError, match="local filters"):
        fit(np.nan_to_num(w), order=3, lag=1.0, client=client)
