"""The daemon in a closed loop through ImageStreamIO streams: with aopredict's own ISIO
implementation as the plant, and (when AOPREDICT_ISIO_SOURCE names a checkout of
milk-org/ImageStreamIO) with a C plant linked to the real library."""
import json
import os
import pathlib
import shutil
import signal
import subprocess
import time

import numpy as np
import pytest

from aopredict import _core
from aopredict.rtc.config import LoopConfig, daemon_command, load_config
from aopredict.rtc.status import read_status

HERE = pathlib.Path(__file__).parent


def _disturbance(n_frames, n, seed=0):
    """Slow sinusoids, one phase per value: the integrator leaves φ(t+1) − φ(t)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames)[:, None]
    period = rng.uniform(150, 300, n)
    return (100 * np.sin(2 * np.pi * t / period + rng.uniform(0, 2 * np.pi, n))).astype(np.float32)


def _start(config, tmp_path, env):
    daemon = subprocess.Popen(daemon_command(config, tmp_path), stderr=subprocess.PIPE, text=True,
                              env=env)
    return daemon


def _stop(daemon):
    daemon.send_signal(signal.SIGTERM)
    _, err = daemon.communicate(timeout=10)
    assert daemon.returncode == 0, err
    return err


def _plant(wfs, dm, phi, frame_of, mask=None, timeout_s=0.5, sign=-1.0):
    """Write φ(t) + sign·u per frame, wait for the daemon's command; the residuals (T, n).

    ``sign`` −1 is aopredict's convention (``s = φ − IM·u``), +1 cacao's modal one."""
    residuals = []
    u = np.zeros(phi.shape[1], np.float32)
    for t in range(len(phi)):
        s = phi[t] + np.float32(sign) * u
        frame = frame_of(s)
        wfs.write(frame)
        deadline = time.monotonic() + timeout_s
        while dm.cnt0 < t + 1 and time.monotonic() < deadline:
            dm.wait(0.05)
        assert dm.cnt0 >= t + 1, f"no command for WFS frame {t}"
        u = dm.read()
        residuals.append(s)
    return np.array(residuals)


@pytest.mark.parametrize("masked", [False, True])
def test_closed_loop_through_isio_streams(loop, tmp_path, monkeypatch, masked):
    shm = tmp_path / "shm"
    shm.mkdir()
    monkeypatch.setenv("MILK_SHM_DIR", str(shm))
    n, n_frames = 20, 600
    if masked:  # a 2-D WFS frame, 6 x 5, of which 20 values are valid; NaN elsewhere
        mask = np.zeros((6, 5), bool)
        mask.ravel()[np.random.default_rng(1).choice(30, n, replace=False)] = True
        np.save(tmp_path / "mask.npy", mask)
        wfs = _core.IsioStream.create(f"{loop}_wfs", [5, 6], 9)

        def frame_of(s):
            full = np.full(30, np.nan, np.float32)
            full[mask.ravel()] = s
            return full
    else:
        wfs = _core.IsioStream.create(f"{loop}_wfs", [n], 9)

        def frame_of(s):
            return s
    _core.IsioStream.create(f"{loop}_dm", [n], 9).close()  # the daemon is its writer
    dm = _core.IsioStream.open(f"{loop}_dm")
    assert dm.claim_semaphore() >= 0
    toml = tmp_path / "loop.toml"
    toml.write_text(f'[loop]\nname = "{loop}"\nn_wfs = {n}\ncommand_clip = 1000.0\n'
                    f'lag = 1.0\npol_delay = 1.0\n'
                    f'[streams]\nwfs = "isio:{loop}_wfs"\ndm = "isio:{loop}_dm"\n'
                    + ('wfs_mask = "mask.npy"\n' if masked else ""))
    config = load_config(toml)
    assert config.wfs_isio == f"{loop}_wfs" and config.dm_isio == f"{loop}_dm"
    daemon = _start(config, tmp_path, dict(os.environ))
    try:
        for _ in range(500):  # the daemon claims a WFS semaphore once it runs
            if read_status(loop) is not None:
                break
            assert daemon.poll() is None, daemon.communicate()[1]
            time.sleep(0.01)
        raw = pathlib.Path(wfs.path).read_bytes()
        off = wfs.layout["offsets"]["semReadPID"]
        assert daemon.pid in np.frombuffer(raw[off:off + 40], np.int32)
        phi = _disturbance(n_frames, n)
        residuals = _plant(wfs, dm, phi, frame_of)
    finally:
        err = _stop(daemon)
    settled = residuals[n_frames // 2:]
    rms_open, rms_closed = float(np.std(phi)), float(np.sqrt(np.mean(settled ** 2)))
    # The unity integrator with a 1-frame delay leaves φ(t) − φ(t − 1): a few percent here.
    step = float(np.sqrt(np.mean(np.diff(phi[n_frames // 2 - 1:], axis=0) ** 2)))
    assert rms_closed < 0.1 * rms_open
    assert rms_closed == pytest.approx(step, rel=0.2)
    assert dm.cnt0 == n_frames
    assert f"stopped after {n_frames} frames (missed 0 in 0 gaps" in err and "bad 0," in err


def test_cacao_modal_loop(loop, tmp_path, monkeypatch):
    """aopredict as the predictive modal controller of a cacao loop: modal residuals read
    from ``aol0_modevalWFS`` (NBmode × 1, as cacao makes it), modal commands written to
    ``aol0_modevalDM``, with cacao's sign (the residual grows with the command: ``s = φ + u``)
    given as ``interaction = -1`` and ``control = -1``. With aopredict's default sign the same
    loop has positive feedback."""
    shm = tmp_path / "shm"
    shm.mkdir()
    monkeypatch.setenv("MILK_SHM_DIR", str(shm))
    n_modes, n_frames = 12, 500
    phi = _disturbance(n_frames, n_modes, seed=3)

    def run(signs):
        for f in shm.iterdir():
            f.unlink()
        wfs = _core.IsioStream.create("aol0_modevalWFS", [n_modes, 1], 9)
        _core.IsioStream.create("aol0_modevalDM", [n_modes, 1], 9).close()
        dm = _core.IsioStream.open("aol0_modevalDM")
        assert dm.claim_semaphore() >= 0
        toml = tmp_path / "modal.toml"
        toml.write_text(f'[loop]\nname = "{loop}"\nn_wfs = {n_modes}\ncommand_clip = 1000.0\n'
                        f'lag = 1.0\npol_delay = 1.0\n'
                        f'[streams]\nwfs = "isio:aol0_modevalWFS"\ndm = "isio:aol0_modevalDM"\n'
                        + signs)
        config = load_config(toml)
        daemon = _start(config, tmp_path, dict(os.environ))
        try:
            off = wfs.layout["offsets"]["semReadPID"]
            for _ in range(500):  # the daemon has claimed a semaphore of the WFS stream
                raw = pathlib.Path(wfs.path).read_bytes()
                if daemon.pid in np.frombuffer(raw[off:off + 40], np.int32):
                    break
                assert daemon.poll() is None, daemon.communicate()[1]
                time.sleep(0.01)
            residuals = _plant(wfs, dm, phi, lambda s: s, sign=+1.0)
        finally:
            _stop(daemon)
            wfs.close()
            dm.close()
        return config, residuals

    config, residuals = run("[matrices]\ninteraction = -1\ncontrol = -1.0\n")
    assert (config.interaction, config.control) == (-1, -1.0)
    settled = residuals[n_frames // 2:]
    step = float(np.sqrt(np.mean(np.diff(phi[n_frames // 2 - 1:], axis=0) ** 2)))
    assert float(np.sqrt(np.mean(settled ** 2))) == pytest.approx(step, rel=0.2)
    assert float(np.sqrt(np.mean(settled ** 2))) < 0.1 * float(np.std(phi))
    # aopredict's own sign on cacao's loop: POL = s + u = φ + 2u is the next command, which
    # doubles each frame until it reaches the clip (1000).
    _, wrong = run("")
    assert float(np.sqrt(np.mean(wrong[n_frames // 2:] ** 2))) > 5 * float(np.std(phi))


def test_recreated_isio_streams_are_reattached(loop, tmp_path, monkeypatch):
    """The camera's and the DM's streams re-created under the running daemon (new inodes):
    it re-opens both and the loop goes on."""
    shm = tmp_path / "shm"
    shm.mkdir()
    monkeypatch.setenv("MILK_SHM_DIR", str(shm))
    n = 8
    wfs = _core.IsioStream.create(f"{loop}_wfs", [n], 9)
    _core.IsioStream.create(f"{loop}_dm", [n], 9).close()
    toml = tmp_path / "loop.toml"
    toml.write_text(f'[loop]\nname = "{loop}"\nn_wfs = {n}\ncommand_clip = 1000.0\n'
                    f'lag = 1.0\npol_delay = 1.0\nstall_timeout_ms = 50\n'
                    f'[streams]\nwfs = "isio:{loop}_wfs"\ndm = "isio:{loop}_dm"\n')
    daemon = _start(load_config(toml), tmp_path, dict(os.environ))

    def commands_for(stream, frames, dm_name, wait=True):
        dm = _core.IsioStream.open(dm_name)
        dm.claim_semaphore()
        start = dm.cnt0
        for _ in range(frames):
            stream.write(np.ones(n, np.float32))
            if wait:
                dm.wait(0.2)
            else:
                time.sleep(0.0005)
        time.sleep(0.2)
        return dm.cnt0 - start

    try:
        for _ in range(500):
            if read_status(loop) is not None:
                break
            time.sleep(0.01)
        assert commands_for(wfs, 50, f"{loop}_dm") == 50
        # The WFS stream re-created: after a second of silence the daemon re-opens it.
        wfs.close()
        os.unlink(shm / f"{loop}_wfs.im.shm")
        wfs = _core.IsioStream.create(f"{loop}_wfs", [n], 9)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            raw = (shm / f"{loop}_wfs.im.shm").read_bytes()
            off = wfs.layout["offsets"]["semReadPID"]
            if daemon.pid in np.frombuffer(raw[off:off + 40], np.int32):
                break
            time.sleep(0.1)
        assert commands_for(wfs, 50, f"{loop}_dm") >= 45
        # The DM stream removed: commands fail and are counted; re-created: within about a
        # second the daemon writes to the new file.
        os.unlink(shm / f"{loop}_dm.im.shm")
        for _ in range(300):
            wfs.write(np.ones(n, np.float32))
            time.sleep(0.005)
        errors = read_status(loop)["dm_errors"]
        assert errors > 0
        _core.IsioStream.create(f"{loop}_dm", [n], 9).close()
        assert commands_for(wfs, 600, f"{loop}_dm", wait=False) > 100
        assert daemon.poll() is None
    finally:
        _stop(daemon)


def test_isio_config_refusals(tmp_path):
    base = '[loop]\nname = "x"\nn_wfs = 4\ncommand_clip = 1.0\n'
    cases = {
        '[streams]\nwfs = "cacao:wfs"\n': "must be \"aopredict\" or \"isio:NAME\"",
        '[streams]\nwfs_mask = "m.npy"\n': "does not exist",
        '[streams]\nisio_owners = ["no-such-user-xyz"]\nwfs = "isio:w"\n': "no user named",
        '[streams]\nisio_owners = "root"\n': "must be a list",
        '[streams]\nfoo = 1\n': "unknown key",
        '[streams]\nwfs = "isio:a/b"\n': "without '/'",
        '[streams]\nwfs = "isio:s"\ndm = "isio:s"\n': "name the same stream",
        'dm_ack = true\n[streams]\nwfs = "isio:w"\n': "dm_ack needs aopredict",
    }
    for extra, reason in cases.items():
        (tmp_path / "c.toml").write_text(base + extra)
        with pytest.raises(ValueError, match=reason):
            load_config(tmp_path / "c.toml")
    np.save(tmp_path / "m.npy", np.ones((2, 3), bool))
    (tmp_path / "c.toml").write_text(base + '[streams]\nwfs = "isio:w"\nwfs_mask = "m.npy"\n')
    with pytest.raises(ValueError, match="6 valid values, loop.n_wfs is 4"):
        daemon_command(load_config(tmp_path / "c.toml"), tmp_path)
    with pytest.raises(ValueError, match="wfs_mask needs an ImageStreamIO"):
        LoopConfig(name="x", n_wfs=4, command_clip=1.0, wfs_mask=tmp_path / "m.npy")


def _build_real_library(source: pathlib.Path, build: pathlib.Path) -> pathlib.Path:
    subprocess.run(["cmake", "-S", str(source), "-B", str(build), "-DCMAKE_BUILD_TYPE=Release"],
                   check=True, capture_output=True)
    subprocess.run(["cmake", "--build", str(build), "-j2"], check=True, capture_output=True)
    lib = next(build.glob("libImageStreamIO.so*"))
    return lib.parent


@pytest.mark.skipif(not os.environ.get("AOPREDICT_ISIO_SOURCE"),
                    reason="AOPREDICT_ISIO_SOURCE does not name an ImageStreamIO checkout")
def test_closed_loop_with_the_real_library_as_plant(loop, tmp_path):
    source = pathlib.Path(os.environ["AOPREDICT_ISIO_SOURCE"])
    libdir = _build_real_library(source, tmp_path / "isio-build")
    plant = tmp_path / "isio_plant"
    subprocess.run([shutil.which("cc") or "cc", "-O2", f"-I{source}", str(HERE / "isio_plant.c"),
                    f"-L{libdir}", "-lImageStreamIO", "-lpthread", "-lm", "-o", str(plant)],
                   check=True, capture_output=True)
    shm = tmp_path / "shm"
    shm.mkdir()
    env = dict(os.environ, MILK_SHM_DIR=str(shm), LD_LIBRARY_PATH=str(libdir))
    n, n_frames = 20, 800
    proc = subprocess.Popen([str(plant), f"{loop}_wfs", f"{loop}_dm", str(n), str(n_frames)],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for _ in range(500):  # the plant creates both streams first
        if (shm / f"{loop}_dm.im.shm").exists() and (shm / f"{loop}_wfs.im.shm").exists():
            break
        time.sleep(0.01)
    toml = tmp_path / "loop.toml"
    toml.write_text(f'[loop]\nname = "{loop}"\nn_wfs = {n}\ncommand_clip = 1000.0\n'
                    f'lag = 1.0\npol_delay = 1.0\n'
                    f'[streams]\nwfs = "isio:{loop}_wfs"\ndm = "isio:{loop}_dm"\n')
    os.environ["MILK_SHM_DIR"] = str(shm)
    try:
        daemon = _start(load_config(toml), tmp_path, env)
        try:
            out, err = proc.communicate(timeout=120)
        finally:
            _stop(daemon)
    finally:
        del os.environ["MILK_SHM_DIR"]
    assert proc.returncode == 0, err
    result = json.loads(out)
    assert result["frames_answered"] >= n_frames - 5
    assert result["rms_closed"] < 0.1 * result["rms_open"]
