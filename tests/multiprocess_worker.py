"""Run by tests/test_multiprocess.py in subprocesses: one process of a training run, through the CLI.

    XLA_FLAGS=--xla_force_host_platform_device_count=2 python tests/multiprocess_worker.py RUN_ROOT AUDIT.json

Reads command lines for `python -m reforma_jax.train` from stdin, one JSON list per line, and runs each in turn in
this process (so that a later one reuses the programs an earlier one compiled), printing `WORKER rc=<code>` after
each; stops at the first failure and exits with its code at once (skipping `jax.distributed`'s shutdown, which would
wait for the peers), else with 0 at the end of stdin. CPU collectives across processes are gloo
(`jax_cpu_collectives_implementation`, set before `--distributed` initializes the runtime). AUDIT.json gets every
file under RUN_ROOT that this process opened for writing from Python (an audit hook on `open`: the run's JSON,
metrics, curve and policy files; Orbax's array data is written by TensorStore, outside Python).
"""

import json
import os
import sys
import traceback
from pathlib import Path

import jax

jax.config.update("jax_cpu_collectives_implementation", "gloo")


def main() -> int:
    root, audit_path = Path(sys.argv[1]).resolve(), Path(sys.argv[2])
    written: set[str] = set()

    def hook(event, args):
        if event == "open" and isinstance(args[0], str | bytes | os.PathLike):
            mode, flags = args[1], args[2]
            writes = (isinstance(mode, str) and any(c in mode for c in "wax+")) or (
                mode is None and isinstance(flags, int) and flags & (os.O_WRONLY | os.O_RDWR))
            path = Path(os.fsdecode(args[0])).resolve()
            if writes and path.is_relative_to(root):
                written.add(str(path.relative_to(root)))

    sys.addaudithook(hook)
    from reforma_jax import train  # after the hook; importing it must not start JAX's backend

    rc = 0
    for line in sys.stdin:
        if not line.strip():
            continue
        try:
            code = train.main(json.loads(line))
        except SystemExit as e:  # argparse's errors (2)
            code = e.code if isinstance(e.code, int) else 1
        except BaseException:  # noqa: BLE001 (any other failure)
            traceback.print_exc()
            code = 1
        print(f"WORKER rc={code}", flush=True)
        rc = code or rc
        if rc:
            break
    audit_path.write_text(json.dumps(sorted(written)))
    return rc


if __name__ == "__main__":
    code = main()
    # a failed process leaves at once: jax.distributed's exit would wait minutes at a barrier for its peers
    if code:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(0)
