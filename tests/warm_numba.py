"""Compile the pipeline's numba kernels in one process before the parallel test run.

numba caches each compiled kernel (``cache=True``).  A kernel compiled while its callees
are compiled in the same process can come out slightly differently (LLVM inlines them
and, under the fast-math flags ``contract`` / ``reassoc``, fuses or reorders across the
call) from one compiled while they are loaded from the cache.  In a fresh checkout the
test workers (pytest-xdist, Dask worker processes, the CLI subprocesses of the resume
tests) compile concurrently, in different orders, so two processes could hold two such
variants and tests that compare outputs across processes (tests/test_pipeline.py,
tests/test_batch.py) saw differences of 1e-13 relative in a validation score.  One
sequential reconstruction first writes one variant of every kernel they use, and all
later processes load it.  (A user's first run compiles sequentially in one process and
writes the cache every later run loads.)

Run by ``make test`` before pytest:  .venv/bin/python tests/warm_numba.py
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path


def main() -> None:
    from lumitexel.cli import main as cli

    t0 = time.time()
    with tempfile.TemporaryDirectory(prefix="lumitexel-warm-") as tmp:
        cap = Path(tmp) / "cap"
        assert cli(["synth", "sphere", "-o", str(cap), "--views", "12", "--resolution", "128",
                    "96", "--materials", "2", "--heldout", "2", "-q"]) == 0  # fmt: skip
        assert cli(["reconstruct", str(cap), "-o", str(Path(tmp) / "w"), "-k", "2",
                    "--texture-size", "64", "--report-views", "2", "-q"]) == 0  # fmt: skip
    print(f"numba kernels compiled and cached in {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
