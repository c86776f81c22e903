"""Segments are 0600: a process of another uid can neither open, change nor remove them.

Root bypasses file permissions, so the checks run in a child process of an
unprivileged system user, ``aopredict-perm-test``, created here when missing
(and removed again at the end only if this test created it). Needs root.
"""
import json
import os
import pwd
import shutil
import stat
import subprocess

import numpy as np
import pytest

from aopredict import _core

USER = "aopredict-perm-test"
M_OUT, M_IN, ORDER = 2, 3, 2

pytestmark = [
    pytest.mark.skipif(os.geteuid() != 0, reason="needs root: creates a user and runs a child as that uid"),
    pytest.mark.skipif(shutil.which("useradd") is None, reason="needs useradd to create the test user"),
]


@pytest.fixture(scope="module")
def user():
    created = False
    try:
        pw = pwd.getpwnam(USER)
    except KeyError:
        r = subprocess.run(["useradd", "--system", "--no-create-home", "--shell", "/usr/sbin/nologin", USER],
                           capture_output=True, text=True)
        if r.returncode not in (0, 9):  # 9: already exists (created meanwhile)
            pytest.fail(f"useradd {USER} failed ({r.returncode}): {r.stderr.strip()}")
        created = r.returncode == 0
        pw = pwd.getpwnam(USER)
    assert pw.pw_uid != 0
    yield pw
    if created:
        subprocess.run(["userdel", USER], capture_output=True)



def loop():
    name = f"perm{os.getpid()}"
    for s in ("wfs", "filter"):
        _core.shm_unlink(name, s)
    yield name
    for s in ("wfs", "filter"):
        _core.shm_unlink(name, s)


def attempts(loop):
    """Every way in, tried by the (unprivileged) calling process; what each did."""
    out = {"euid": os.geteuid(), "egid": os.getegid(), "groups": os.getgroups()}

    def attempt(key, f):
        try:
            r = f()
            out[key] = {"ok": True, "result": repr(r)[:200]}
        except BaseException as exc:  # noqa: BLE001 - reported to the parent
            out[key] = {"ok": False, "exc": type(exc).__name__, "msg": str(exc)}

    stream, filt = paths(loop)
    attempt("reader", lambda: _core.ShmReader(loop, "wfs"))
    attempt("consumer", lambda: _core.FilterConsumer(loop, M_OUT, M_IN, ORDER))
    attempt("publisher_attach", lambda: _core.FilterPublisher(loop, M_OUT, M_IN, ORDER, attach=True))
    if hasattr(_core, "shm_inspect"):
        attempt("inspect", lambda: _core.shm_inspect(f"aopredict.{loop}.wfs"))
    for key, path in (("stream", stream), ("filter", filt)):
        attempt(f"open_rb_{key}", lambda: open(path, "rb").read(1))
        attempt(f"open_rw_{key}", lambda: open(path, "r+b").write(b"x"))
        attempt(f"unlink_{key}", lambda: os.unlink(path))
    attempt("shm_unlink", lambda: _core.shm_unlink(loop, "wfs"))
    return out


def as_user(pw, f, *args):
    """f(*args) in a forked child that dropped to pw's uid and gid (no supplementary groups).

    A fork, not an exec: the venv's interpreter may be a link into /root (mode 0700), which
    the other uid cannot execute; the module is already loaded, and every open happens after
    the drop."""
    rfd, wfd = os.pipe()
    pid = os.fork()
    if pid == 0:
        data = "{}"
        try:
            os.close(rfd)
            os.setgroups([])
            os.setgid(pw.pw_gid)
            os.setuid(pw.pw_uid)
            data = json.dumps(f(*args))
        except BaseException as exc:  # noqa: BLE001
            data = json.dumps({"child_error": f"{type(exc).__name__}: {exc}"})
        finally:
            try:
                with os.fdopen(wfd, "w") as fh:
                    fh.write(data)
            finally:
                os._exit(0)
    os.close(wfd)
    with os.fdopen(rfd) as fh:
        data = fh.read()
    _, status = os.waitpid(pid, 0)
    assert os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0, f"child status {status}"
    res = json.loads(data)
    assert "child_error" not in res, res["child_error"]
    return res


def paths(loop):
    return f"/dev/shm/aopredict.{loop}.wfs", f"/dev/shm/aopredict.{loop}.filter"


def test_other_uid_cannot_open_segments(user, loop):
    old = os.umask(0)  # 0600 must not depend on the creator's umask
    try:
        w = _core.ShmWriter(loop, "wfs", 5, 4)
        pub = _core.FilterPublisher(loop, M_OUT, M_IN, ORDER)
    finally:
        os.umask(old)
    w.write(np.arange(5, dtype=np.float32))
    pub.publish(np.ones((M_OUT, M_IN * ORDER), np.float32), lag=2.0, pol_delay=2.0)
    before = {}
    for p in paths(loop):
        st = os.stat(p)
        assert stat.S_IMODE(st.st_mode) == 0o600, f"{p}: mode {oct(stat.S_IMODE(st.st_mode))}"
        assert (st.st_uid, st.st_gid) == (os.geteuid(), os.getegid())
        before[p] = open(p, "rb").read()

    res = as_user(user, attempts, loop)
    assert (res["euid"], res["egid"], res["groups"]) == (user.pw_uid, user.pw_gid, [])

    for key in ("reader", "consumer", "publisher_attach"):
        assert not res[key]["ok"], f"{key}: opened by uid {user.pw_uid}: {res[key]}"
        assert res[key]["exc"] == "ValueError" and "Permission denied" in res[key]["msg"], res[key]
    if "inspect" in res:  # may report the segment invalid instead of raising, but must not read it
        i = res["inspect"]
        assert not i["ok"] and i["exc"] == "ValueError" or "Permission denied" in i.get("result", ""), i
    for key in ("stream", "filter"):
        for op in ("open_rb", "open_rw", "unlink"):
            a = res[f"{op}_{key}"]
            assert not a["ok"] and a["exc"] == "PermissionError", f"{op} {key}: {a}"
    a = res["shm_unlink"]  # sticky /dev/shm: refused (False or ValueError), never removed
    assert not a["ok"] or a["result"] == "False", a

    for p in paths(loop):
        assert os.path.exists(p), f"{p} was removed by uid {user.pw_uid}"
        assert stat.S_IMODE(os.stat(p).st_mode) == 0o600
        assert open(p, "rb").read() == before[p], f"{p} changed"
    r2 = _core.ShmReader(loop, "wfs")
    assert r2.frame_counter == 1
    np.testing.assert_array_equal(r2.read_latest()[1], np.arange(5))
