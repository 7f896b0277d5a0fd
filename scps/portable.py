"""``eval "$(python -m scps.portable)"``: export portable numerics in a shell (:mod:`scps.numerics`).

Every later process started from that shell (``python my_script.py``, a pool, a Ray driver)
computes with the x86-64-v2 kernels, as the ``scps`` command does by default.
"""

from scps.numerics import shell_exports

if __name__ == "__main__":
    print(shell_exports())
