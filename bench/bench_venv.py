"""What the Python baselines share: bench/.venv, created on first use with the package a script
needs, and the script run again inside it when the running Python lacks that package."""
import os, subprocess, sys

HERE = os.path.dirname(os.path.abspath(__file__))
VENV = os.path.join(HERE, ".venv")


def ensure(module, package, script):
    """Returns when `module` imports; otherwise creates bench/.venv (once), installs `package`
    into it (once) and runs `script` again with the venv's Python, with the same arguments."""
    try:
        __import__(module)
        return
    except ImportError:
        pass
    py = os.path.join(VENV, "bin", "python")
    if os.path.abspath(sys.executable) != os.path.abspath(py):
        if not os.path.exists(py):
            print(f"{script}: creating bench/.venv and installing {package} (once)", file=sys.stderr)
            subprocess.check_call([sys.executable, "-m", "venv", VENV])
        r = subprocess.run([py, "-c", f"import {module}"], capture_output=True)
        if r.returncode != 0:
            subprocess.check_call([py, "-m", "pip", "install", "--quiet", package])
        os.execv(py, [py] + sys.argv)
    raise SystemExit(f"{module} is not importable in bench/.venv")


def rate(step, seconds, warmup):
    """Calls of `step` per second over `seconds`, after `warmup` calls."""
    import time

    for _ in range(warmup):
        step()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        step()
        n += 1
    return n / (time.perf_counter() - t0)
