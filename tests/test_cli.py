"""The CLI skeleton: version, help, error exit codes."""
import subprocess
import sys


def run(*args):
    return subprocess.run([sys.executable, "-m", "cli.main", *args], capture_output=True, text=True)


def test_version_and_help():
    r = run("--version")
    assert r.returncode == 0 and "mvsrecon 0." in r.stdout
    r = run("--help")
    assert r.returncode == 0 and "point cloud" in r.stdout


def test_user_error_exits_2_with_path_and_fix(capsys):
    from cli import app as app_mod
    from mvsrecon.errors import InputError

    @app_mod.app.command("boom-test", hidden=True)
    def boom():
        raise InputError("no images here", "/nowhere", "pass a folder with photos")

    try:
        import pytest

        with pytest.raises(SystemExit) as e:
            app_mod.main(["boom-test"])
        assert e.value.code == 2
        err = capsys.readouterr().err
        assert "no images here" in err and "/nowhere" in err and "pass a folder with photos" in err
    finally:
        app_mod.app.registered_commands = [c for c in app_mod.app.registered_commands if c.name != "boom-test"]


def test_unexpected_error_exits_1_without_traceback(capsys):
    from cli import app as app_mod

    @app_mod.app.command("crash-test", hidden=True)
    def crash():
        raise ValueError("kaboom")

    import pytest

    try:
        with pytest.raises(SystemExit) as e:
            app_mod.main(["crash-test"])
        assert e.value.code == 1
        err = capsys.readouterr().err
        assert "kaboom" in err and "Traceback" not in err
        with pytest.raises(SystemExit):
            app_mod.main(["--debug", "crash-test"])
        assert "Traceback" in capsys.readouterr().err
    finally:
        app_mod.app.registered_commands = [c for c in app_mod.app.registered_commands if c.name != "crash-test"]


def test_usage_errors_exit_2_with_the_usage_line():
    for args, said in ((["fuse", "--bogus", "x"], "--bogus"), (["infer", "x", "--num-src", "abc"], "--num-src"),
                       (["fuse"], "WORKSPACE")):
        r = run(*args)
        assert r.returncode == 2, (args, r.stderr)
        assert "Usage:" in r.stderr and "--help" in r.stderr and said in r.stderr, (args, r.stderr)
        assert "unexpected error" not in r.stderr and "Traceback" not in r.stderr
