"""Run an example stage with a fault injected (used by tests/test_reliability.py, not a test itself).

    python tests/fault_runner.py --kill-at-write N examples/rotation/train_online.py key=value ...
    python tests/fault_runner.py --kill-at-file NAME N examples/rotation/train_online.py key=value ...

``--kill-at-write N`` makes the N-th file write of a checkpoint generation (chunk, learner, records, manifest
or the CURRENT pointer, counted over the whole process) write half its bytes, fsync them, and then
``SIGKILL`` the process: a power cut in the middle of a checkpoint, at a chosen point. ``--kill-at-file
NAME N`` does the same at the N-th write of a file whose name contains ``NAME`` (``manifest.json``,
``CURRENT``, ``chunk-``, ...): a chosen kind of write.
"""
import os
import runpy
import signal
import sys
from pathlib import Path

import torchrl_mpc.persistence.generations as generations


def main() -> None:
    args = sys.argv[1:]
    kill_at, name = None, None
    if args and args[0] == "--kill-at-write":
        kill_at, args = int(args[1]), args[2:]
    elif args and args[0] == "--kill-at-file":
        name, kill_at, args = args[1], int(args[2]), args[3:]
    script = Path(args[0]).resolve()
    write = generations._write_file
    calls = 0

    def faulty_write(path, data):
        nonlocal calls
        calls += name is None or name in Path(path).name
        if calls == kill_at:
            with open(path, "wb") as f:
                f.write(data[: len(data) // 2])
                f.flush()
                os.fsync(f.fileno())
            os.kill(os.getpid(), signal.SIGKILL)
        write(path, data)

    generations._write_file = faulty_write
    sys.argv = [str(script), *args[1:]]
    sys.path.insert(0, str(script.parent))
    runpy.run_path(str(script), run_name="__main__")


if __name__ == "__main__":
    main()
