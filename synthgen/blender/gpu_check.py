"""``python -m synthgen.blender.gpu_check``: exit 0 and print the backend when Cycles sees a GPU, else 1.

Run by ``synthgen render`` before anything is written when a recipe asks for ``render.device=gpu``.
"""

from __future__ import annotations

import sys


def main() -> int:
    """Print the GPU backend Cycles would use, or the reason there is none. Example: see module doc."""
    from synthgen.blender.scene import RenderSetupError, enable_gpu

    try:
        print(enable_gpu())
    except RenderSetupError as exc:
        print(exc, file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
