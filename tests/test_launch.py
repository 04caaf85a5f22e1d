"""autospeed_rl.launch: a script forked from the server runs as ``python script`` would."""

import subprocess
import sys
import textwrap

import pytest

from autospeed_rl.launch import run_script

SCRIPT = textwrap.dedent(
    """
    import atexit, json, os, sys
    from pathlib import Path

    atexit.register(lambda: print("atexit ran"))
    print(json.dumps({"argv": sys.argv, "cwd": os.getcwd(), "path0": sys.path[0],
                      "name": __name__, "marker": os.environ.get("LAUNCH_MARKER")}))
    print("to stderr", file=sys.stderr)
    if sys.argv[1] == "exit":
        raise SystemExit(int(sys.argv[2]))
    if sys.argv[1] == "raise":
        raise RuntimeError("the script failed")
    if sys.argv[1] == "nested":  # a launched script's own launch writes to the same files
        from autospeed_rl.launch import run_script
        run_script(__file__, "exit", "0", check=True)
    """
)


@pytest.fixture
def script(tmp_path):
    path = tmp_path / "scripts" / "probe.py"
    path.parent.mkdir()
    path.write_text(SCRIPT)
    return path


def launched(script, tmp_path, *args, **kwargs):
    """run_script's result with what the script wrote to its stdout and stderr files."""
    out, err = tmp_path / "out", tmp_path / "err"
    with out.open("w") as stdout, err.open("w") as stderr:
        done = run_script(script, *args, stdout=stdout.fileno(), stderr=stderr.fileno(), **kwargs)
    return done, out.read_text(), err.read_text()


def test_the_script_runs_as_python_runs_it(script, tmp_path):
    import json

    env = {"LAUNCH_MARKER": "given", "PATH": "/usr/bin"}
    done, out, err = launched(script, tmp_path, "exit", "0", cwd=tmp_path, env=env)
    expected = subprocess.run(
        [sys.executable, str(script), "exit", "0"], cwd=tmp_path, env=env,
        capture_output=True, text=True,
    )  # fmt: skip
    assert done.returncode == expected.returncode == 0
    assert done.args == [sys.executable, str(script), "exit", "0"]
    assert (out, err) == (expected.stdout, expected.stderr)
    printed = json.loads(out.splitlines()[0])
    assert printed == {
        "argv": [str(script), "exit", "0"], "cwd": str(tmp_path), "name": "__main__",
        "path0": str(script.parent), "marker": "given",
    }  # fmt: skip
    assert out.splitlines()[-1] == "atexit ran"


def test_exit_status_and_errors_are_the_scripts(script, tmp_path):
    done, _, _ = launched(script, tmp_path, "exit", "3")
    assert done.returncode == 3
    done, _, err = launched(script, tmp_path, "raise")
    assert done.returncode == 1 and "RuntimeError: the script failed" in err
    with pytest.raises(subprocess.CalledProcessError) as refused:
        launched(script, tmp_path, "exit", "4", check=True)
    assert refused.value.returncode == 4


def test_a_launched_scripts_own_launch_writes_where_it_writes(script, tmp_path):
    done, out, err = launched(script, tmp_path, "nested")
    assert done.returncode == 0
    assert out.count("atexit ran") == 2 and err.count("to stderr") == 2
    assert '"argv": [' in out.splitlines()[1]  # the nested run's line, after its parent's


def test_a_run_past_its_timeout_is_killed(tmp_path):
    script = tmp_path / "sleeps.py"
    script.write_text("import time\ntime.sleep(60)\n")
    with pytest.raises(subprocess.TimeoutExpired):
        run_script(script, timeout=1)


def test_an_interrupted_caller_takes_the_run_down_with_it(tmp_path):
    import os
    import signal
    import threading

    script = tmp_path / "sleeps.py"
    pid_file = tmp_path / "pid"
    script.write_text(
        f"import os, time\nopen({str(pid_file)!r}, 'w').write(str(os.getpid()))\ntime.sleep(60)\n"
    )

    class Interrupted(Exception):
        pass

    def interrupt(signum, frame):
        raise Interrupted

    previous = signal.signal(signal.SIGUSR1, interrupt)
    timer = threading.Timer(3.0, os.kill, (os.getpid(), signal.SIGUSR1))
    timer.start()
    try:
        with pytest.raises(Interrupted):
            run_script(script, timeout=60)
    finally:
        timer.cancel()
        signal.signal(signal.SIGUSR1, previous)
    pid = int(pid_file.read_text())
    with pytest.raises(ProcessLookupError):  # killed and reaped, as subprocess.run does
        os.kill(pid, 0)
