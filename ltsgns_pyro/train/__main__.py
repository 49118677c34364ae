"""``python -m ltsgns_pyro.train ARGS`` = ``ltsgns train ARGS``; the entry point for
``torchrun --nproc_per_node N -m ltsgns_pyro.train --config ... --data ... --out ...`` (data-parallel training,
:mod:`ltsgns_pyro.train.distributed`).

This file is a launcher script, the top of the stack like ``ltsgns_pyro.cli``, not part of the train layer:
it hands its arguments to the CLI's ``train`` command (looked up at run time, so no library module of the train
layer depends on the CLI).
"""

import importlib
import sys

if __name__ == "__main__":
    sys.exit(importlib.import_module("ltsgns_pyro.cli").main(["train", *sys.argv[1:]]))
