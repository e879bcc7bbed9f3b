"""Evaluate a checkpoint with the paper's protocols (the official evaluate_stereo.py).

    python eval.py --model selective_igev --checkpoint sceneflow.msgpack \
        --dataset sceneflow --root /data/SceneFlow --iters 32

Protocols, flags and outputs: selective_jax/evaluation.py (``python eval.py --help``).
"""

import sys

from selective_jax.evaluation import main

if __name__ == "__main__":
    sys.exit(main())
