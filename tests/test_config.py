"""Loop TOML → daemon command line (aopredict.rtc.config): the daemon settings of issue 8
(group, stall, filter acceptance, frame clock) and the private directory of the matrices.
Nothing here starts the daemon."""
import grp
import os
import stat
import tempfile

import numpy as np
import pytest
from astropy.io import fits

from aopredict.rtc.config import LoopConfig, daemon_command, load_config

BASE = '[loop]\nname = "abc"\nn_wfs = 4\ncommand_clip = 5.0\n'


def flag(argv, name):
    """The value after ``--name`` (exactly one occurrence)."""
    assert argv.count(f"--{name}") == 1, name
    return argv[argv.index(f"--{name}") + 1]


def loop_file(tmp_path, extra=""):
    path = tmp_path / "loop.toml"
    path.write_text(BASE + extra)
    return path


def own_group():
    """(name, gid) of a group that exists: the process's effective group."""
    gid = os.getegid()
    return grp.getgrgid(gid).gr_name, gid


def unused_gid():
    gids = {g.gr_gid for g in grp.getgrall()}
    return next(g for g in range(60000, 2**31 - 1) if g not in gids)


def test_defaults_are_passed_explicitly(tmp_path):
    argv = daemon_command(load_config(loop_file(tmp_path)))
    assert flag(argv, "stall-timeout-ms") == "200"
    assert flag(argv, "stall-action") == "hold"
    assert float(flag(argv, "trainer-max-age-s")) == 0.0
    assert float(flag(argv, "noise-gain-max")) == 50.0
    assert float(flag(argv, "dc-gain-max")) == 4.0
    assert flag(argv, "adopt-filter") == "0"
    assert flag(argv, "frame-clock") == "stream"
    assert flag(argv, "dm-ack") == "0" and flag(argv, "catch-up-frames") == "1"
    assert float(flag(argv, "dm-stroke")) == 0.0
    assert float(flag(argv, "watchdog-factor")) == 0.0 and flag(argv, "watchdog-frames") == "50"
    assert float(flag(argv, "probe-rms")) == 0.0 and flag(argv, "probe-seed") == "1"
    assert flag(argv, "group") == "-1"  # no group: the daemon's segments stay 0600


def test_each_new_key_maps_to_its_flag(tmp_path):
    name, gid = own_group()
    extra = (f'group = "{name}"\nstall_timeout_ms = 35\nstall_action = "zero"\n'
             'trainer_max_age_s = 2.5\nnoise_gain_max = 12.0\ndc_gain_max = 1.5\n'
             'adopt_filter = true\nframe_clock = "tag"\ndm_ack = true\ncatch_up_frames = 0\n')
    config = load_config(loop_file(tmp_path, extra))
    assert (config.group, config.gid, config.stall_timeout_ms, config.stall_action,
            config.trainer_max_age_s, config.noise_gain_max, config.dc_gain_max,
            config.adopt_filter, config.frame_clock, config.dm_ack, config.catch_up_frames) == (
        name, gid, 35, "zero", 2.5, 12.0, 1.5, True, "tag", True, 0)
    argv = daemon_command(config)
    assert flag(argv, "group") == str(gid)  # numeric, whatever the file says
    assert flag(argv, "stall-timeout-ms") == "35"
    assert flag(argv, "stall-action") == "zero"
    assert float(flag(argv, "trainer-max-age-s")) == 2.5
    assert float(flag(argv, "noise-gain-max")) == 12.0
    assert float(flag(argv, "dc-gain-max")) == 1.5
    assert flag(argv, "adopt-filter") == "1"
    assert flag(argv, "frame-clock") == "tag"
    assert flag(argv, "dm-ack") == "1" and flag(argv, "catch-up-frames") == "0"
    # A gid works as well as a name, and integers are accepted for the real-valued keys.
    config = load_config(loop_file(tmp_path, f"group = {gid}\ntrainer_max_age_s = 3\n"))
    argv = daemon_command(config)
    assert flag(argv, "group") == str(gid) and float(flag(argv, "trainer-max-age-s")) == 3.0


@pytest.mark.parametrize("line, key", [
    ('group = "no-such-group-aopredict"', "loop.group"),
    ("group = -1", "loop.group"),
    ("group = 1.5", "loop.group"),
    ("group = true", "loop.group"),
    ("stall_timeout_ms = 0", "loop.stall_timeout_ms"),
    ("stall_timeout_ms = 20.5", "loop.stall_timeout_ms"),
    ("stall_timeout_ms = true", "loop.stall_timeout_ms"),
    ('stall_action = "freeze"', "loop.stall_action"),
    ("trainer_max_age_s = -0.1", "loop.trainer_max_age_s"),
    ("trainer_max_age_s = nan", "loop.trainer_max_age_s"),
    ('trainer_max_age_s = "1"', "loop.trainer_max_age_s"),
    ("noise_gain_max = 0.0", "loop.noise_gain_max"),
    ("noise_gain_max = inf", "loop.noise_gain_max"),
    ("dc_gain_max = -4.0", "loop.dc_gain_max"),
    ("dc_gain_max = false", "loop.dc_gain_max"),
    ("adopt_filter = 1", "loop.adopt_filter"),
    ('adopt_filter = "yes"', "loop.adopt_filter"),
    ('frame_clock = "wall"', "loop.frame_clock"),
    ("dm_ack = 1", "loop.dm_ack"),
    ("catch_up_frames = -1", "loop.catch_up_frames"),
    ("catch_up_frames = 65", "loop.catch_up_frames"),
    ("catch_up_frames = 1.0", "loop.catch_up_frames"),
    ("dm_stroke = -1.0", "loop.dm_stroke"),
    ("dm_stroke = inf", "loop.dm_stroke"),
    ("watchdog_factor = -2.0", "loop.watchdog_factor"),
    ("watchdog_frames = 1", "loop.watchdog_frames"),
    ("watchdog_factor = 0.5", "loop.watchdog_factor"),
    ("probe_rms = -1.0", "loop.probe_rms"),
    ("probe_rms = nan", "loop.probe_rms"),
    ("probe_rms = 1e9", "loop.probe_rms"),  # above the command clip
    ("probe_seed = -1", "loop.probe_seed"),
    ("probe_seed = 1.5", "loop.probe_seed"),
    ("frame_clocks = 1", "frame_clocks"),  # unknown key, refused by name
])
def test_bad_values_are_refused_by_key(tmp_path, line, key):
    with pytest.raises(ValueError, match=key):
        load_config(loop_file(tmp_path, line + "\n"))


def test_unknown_gid_is_refused():
    with pytest.raises(ValueError, match="loop.group: no group with gid"):
        LoopConfig(name="abc", n_wfs=4, command_clip=1.0, group=unused_gid())


# -- where the matrices go -----------------------------------------------------------------
@pytest.fixture
def with_matrix(tmp_path):
    """A config with an interaction matrix, so that daemon_command writes a .npy file."""
    im = tmp_path / "im.fits"
    fits.writeto(im, np.arange(16, dtype=np.float32).reshape(4, 4))
    return LoopConfig(name="abc", n_wfs=4, command_clip=1.0, interaction=im)


def matrix_file(argv):
    return flag(argv, "im")


def test_default_directory_is_fresh_and_private(with_matrix, tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # mkdtemp's default parent
    first, second = (os.path.dirname(matrix_file(daemon_command(with_matrix))) for _ in "ab")
    assert first != second  # a new directory per command line, never a predictable one
    for directory in (first, second):
        info = os.stat(directory)
        assert os.path.dirname(directory) == str(tmp_path)
        assert os.path.basename(directory).startswith("aopredict-")
        assert stat.S_IMODE(info.st_mode) == 0o700 and info.st_uid == os.geteuid()
    np.testing.assert_array_equal(np.load(os.path.join(first, "abc.im.npy")),
                                  np.arange(16).reshape(4, 4))


def test_no_matrices_no_directory(tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    daemon_command(LoopConfig(name="abc", n_wfs=4, command_clip=1.0))
    assert not [p for p in tmp_path.iterdir() if p.name.startswith("aopredict-")]


def test_given_workdir_gets_a_private_subdirectory(with_matrix, tmp_path):
    workdir = tmp_path / "new" / "work"  # made if missing
    file = matrix_file(daemon_command(with_matrix, workdir))
    directory = os.path.dirname(file)
    assert os.path.dirname(directory) == str(workdir)
    assert stat.S_IMODE(os.stat(directory).st_mode) == 0o700
    assert stat.S_IMODE(os.stat(workdir).st_mode) & 0o077 == 0
    assert os.path.dirname(matrix_file(daemon_command(with_matrix, workdir))) != directory


@pytest.mark.parametrize("mode", [0o777, 0o1777, 0o770, 0o720, 0o702])
def test_group_or_world_writable_workdir_is_refused(with_matrix, tmp_path, mode):
    workdir = tmp_path / "shared"
    workdir.mkdir()
    workdir.chmod(mode)
    with pytest.raises(ValueError, match="writable by group or others"):
        daemon_command(with_matrix, workdir)
    with pytest.raises(ValueError, match="writable by group or others"):  # matrices or not
        daemon_command(LoopConfig(name="abc", n_wfs=4, command_clip=1.0), workdir)
    assert list(workdir.iterdir()) == []  # nothing written there
    workdir.chmod(0o755)
    assert daemon_command(with_matrix, workdir)


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to chown a directory to another uid")
def test_workdir_of_another_user_is_refused(with_matrix, tmp_path):
    workdir = tmp_path / "theirs"
    workdir.mkdir(mode=0o700)
    os.chown(workdir, 65534, 65534)
    with pytest.raises(ValueError, match="owned by uid 65534"):
        daemon_command(with_matrix, workdir)
    assert list(workdir.iterdir()) == []


def test_group_option_sets_the_policy_of_this_process(loop):
    """--group on the plant and trainer: this process then creates 0660 segments with the
    group, accepts them, and refuses them again without the group (0660 > 0600)."""
    import argparse
    import os
    import stat

    from aopredict import _core
    from aopredict.rtc import config as cfgmod

    parser = argparse.ArgumentParser()
    cfgmod.add_group_argument(parser)
    gid = os.getgid()
    try:
        cfgmod.apply_group(parser.parse_args(["--group", str(gid)]).group)
        assert _core.shm_mode() == 0o660
        w = _core.ShmWriter(loop, "g", 4, 2)
        st = os.stat(f"/dev/shm/aopredict.{loop}.g")
        assert stat.S_IMODE(st.st_mode) == 0o660 and st.st_gid == gid
        _core.ShmReader(loop, "g")
        cfgmod.apply_group(parser.parse_args([]).group)
        assert _core.shm_mode() == 0o600
        with pytest.raises(ValueError, match="mode 0660"):
            _core.ShmReader(loop, "g")
        del w
        with pytest.raises(ValueError, match="no group"):
            cfgmod.apply_group("no-such-group-aopredict")
    finally:
        _core.set_shm_group(-1)
        _core.shm_unlink(loop, "g")


def test_filter_file_of_another_pol_delay_or_loop_is_refused(tmp_path):
    """A Filter file that says what it was trained for must match the loop (docs/rtc.md)."""
    from aopredict.filter import Filter
    from aopredict.rtc.config import LoopConfig, daemon_command

    matrix = np.zeros((4, 8), np.float32)
    matrix[:, :4] = np.eye(4)
    base = dict(name="fl", n_wfs=4, order=2, command_clip=1.0, lag=2.0, pol_delay=1.5)
    cases = {"good": (1.5, "fl", None), "old": (None, None, None),
             "delay": (2.0, "fl", "pol_delay 2.0"), "loop": (1.5, "other", "loop 'other'")}
    for name, (pol_delay, loop, error) in cases.items():
        path = tmp_path / f"{name}.fits"
        Filter(matrix, 2, 2.0, pol_delay=pol_delay, loop=loop).save(path)
        config = LoopConfig(filter=path, **base)
        if error is None:
            assert "--filter" in daemon_command(config)
        else:
            with pytest.raises(ValueError, match=error):
                daemon_command(config)


def test_a_filter_of_targets_sets_the_daemons_target_space(tmp_path):
    """§7.1: an off-axis filter (targets = the same elements in another direction) runs like
    any other; one of fewer targets sets --n-target and needs a CM file (n_act, k)."""
    from astropy.io import fits

    from aopredict.filter import Filter
    from aopredict.rtc.config import LoopConfig, daemon_command

    base = dict(name="tg", n_wfs=4, order=2, command_clip=1.0, lag=2.0)
    same = np.zeros((4, 8))
    same[:, :4] = 0.9 * np.eye(4)
    Filter(same, 2, 2.0, m_telemetry=4, targets=True).save(tmp_path / "same.fits")
    argv = daemon_command(LoopConfig(filter=tmp_path / "same.fits", **base))
    assert argv[argv.index("--n-target") + 1] == "4"
    Filter(same[:3], 2, 2.0, m_telemetry=4, targets=True).save(tmp_path / "small.fits")
    with pytest.raises(ValueError, match="give the control matrix"):
        daemon_command(LoopConfig(filter=tmp_path / "small.fits", **base))
    fits.writeto(tmp_path / "cm43.fits", np.ones((4, 3), np.float32))
    fits.writeto(tmp_path / "cm44.fits", np.ones((4, 4), np.float32))
    argv = daemon_command(LoopConfig(filter=tmp_path / "small.fits", control=tmp_path / "cm43.fits",
                                     **base), workdir=tmp_path / "w")
    assert argv[argv.index("--n-target") + 1] == "3"
    assert np.load(argv[argv.index("--filter") + 1]).shape == (3, 8)
    with pytest.raises(ValueError, match=r"shape \(4, 4\), expected \(4, 3\)"):
        daemon_command(LoopConfig(filter=tmp_path / "small.fits", control=tmp_path / "cm44.fits",
                                  **base), workdir=tmp_path / "w")
    fusion = np.zeros((4, 10))
    Filter(fusion, 2, 2.0).save(tmp_path / "fusion.fits")  # m_in 5: one other sensor
    with pytest.raises(ValueError, match="other sensors"):
        daemon_command(LoopConfig(filter=tmp_path / "fusion.fits", **base))


def test_another_sensor_is_configured_and_checked(tmp_path):
    """streams.extra, loop.n_extra / extra_ratio / extra_stale_frames and
    matrices.fallback_filter (docs/rtc.md, "Other sensors")."""
    from aopredict.filter import Filter
    from aopredict.rtc.config import LoopConfig, daemon_command, load_config

    fused = np.zeros((4, 2 * 6))
    fused[:, :4] = np.eye(4)
    Filter(fused, 2, 2.0).save(tmp_path / "fused.fits")  # m_in 6: 2 other values
    Filter.identity(4, 2, 2.0).save(tmp_path / "plain.fits")
    (tmp_path / "loop.toml").write_text(
        '[loop]\nname = "ex"\nn_wfs = 4\norder = 2\ncommand_clip = 1.0\nn_extra = 2\n'
        'extra_ratio = 4\nextra_stale_frames = 7\n[streams]\nextra = "acc"\n'
        '[matrices]\nfilter = "fused.fits"\nfallback_filter = "plain.fits"\n')
    config = load_config(tmp_path / "loop.toml")
    argv = daemon_command(config, workdir=tmp_path / "w")
    for flag, value in (("--extra-stream", "acc"), ("--n-extra", "2"), ("--extra-ratio", "4"),
                        ("--extra-stale-frames", "7")):
        assert argv[argv.index(flag) + 1] == value
    assert np.load(argv[argv.index("--filter") + 1]).shape == (4, 12)
    assert np.load(argv[argv.index("--fallback-filter") + 1]).shape == (4, 8)
    base = dict(name="ex", n_wfs=4, order=2, command_clip=1.0)
    for bad, match in (
            (dict(n_extra=2), "go together"), (dict(extra_stream="acc"), "go together"),
            (dict(n_extra=2, extra_stream="wfs"), "a stream of the loop's own"),
            (dict(n_extra=2, extra_stream="a/b"), "a stream of the loop's own"),
            (dict(n_extra=2, extra_stream="acc", extra_ratio=0), "extra_ratio"),
            (dict(n_extra=2, extra_stream="acc", extra_stale_frames=0), "extra_stale_frames"),
            (dict(fallback_filter=tmp_path / "plain.fits"), "for a loop with streams.extra"),
            (dict(extra_ratio=4), "for a loop with streams.extra"),
            (dict(extra_stale_frames=9), "for a loop with streams.extra")):
        with pytest.raises(ValueError, match=match):
            LoopConfig(**base, **bad)
    extra = dict(n_extra=2, extra_stream="acc")
    with pytest.raises(ValueError, match="takes 0 other sensors' values per frame; the loop gives it 2"):
        daemon_command(LoopConfig(**base, **extra, filter=tmp_path / "plain.fits"), tmp_path / "w")
    with pytest.raises(ValueError, match="takes 2 other sensors' values per frame; the loop gives it 0"):
        daemon_command(LoopConfig(**base, **extra, filter=tmp_path / "fused.fits",
                                  fallback_filter=tmp_path / "fused.fits"), tmp_path / "w")
    Filter(np.hstack([np.eye(4), np.zeros((4, 4))]), 2, 2.0, m_telemetry=4,
           targets=True).save(tmp_path / "offaxis.fits")
    with pytest.raises(ValueError, match="must predict the same thing"):
        daemon_command(LoopConfig(**base, **extra, filter=tmp_path / "fused.fits",
                                  fallback_filter=tmp_path / "offaxis.fits"), tmp_path / "w")
