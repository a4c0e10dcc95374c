"""xxh3-64 one-shot digests (the format's row digest): bit-identical to python-xxhash, and GB/s with 1 and 2 threads.

Each candidate that imports is checked against ``xxhash.xxh3_64_intdigest`` on 14 input sizes (0 B to 458,752 B,
around xxh3's 240 B and python-xxhash's 64 KiB boundaries), then timed hashing rows of 458,752 B (a
``teacher/hidden`` row), 150,528 B (a frame) and 3,072 B, from a buffer that stays in L3, by one thread and by two
threads splitting the rows; the median of 5 passes (min-max). Two threads only gain where the call releases the GIL.
Candidates: python-xxhash, ry (``ry.xxhash``), hashcodecs. Run it in a scratch venv, not the project's:

    python -m venv /tmp/hashvenv && /tmp/hashvenv/bin/pip install numpy xxhash ry hashcodecs
    /tmp/hashvenv/bin/python tools/bench/digests.py
"""
import statistics
import threading
import time

import numpy as np
import xxhash

cands = {}
cands[f"xxhash {xxhash.VERSION} xxh3_64_intdigest"] = xxhash.xxh3_64_intdigest
try:
    import ry
    import ry.xxhash as rx
    cands[f"ry {ry.__version__} xxh3_64_intdigest"] = rx.xxh3_64_intdigest
except ImportError:
    pass
try:
    from importlib.metadata import version

    import hashcodecs
    cands[f"hashcodecs {version('hashcodecs')} xxh3_64"] = hashcodecs.xxh3_64
except ImportError:
    pass

rng = np.random.default_rng(0)
ref = xxhash.xxh3_64_intdigest
for size in (0, 1, 8, 17, 64, 129, 240, 241, 1000, 3 * 1024, 65536, 65537, 150528, 458752):
    b = rng.integers(0, 256, size, dtype=np.uint8)
    for name, h in cands.items():
        assert h(b) == ref(b), (name, size)
        assert h(memoryview(b)) == ref(b), (name, size)
print("bit-identical to xxhash.xxh3_64_intdigest on 14 sizes 0..458752 B: " + ", ".join(cands))

def run(h, rows, threads, reps):
    parts = [rows[i::threads] for i in range(threads)]
    def work(p):
        for _ in range(reps):
            for r in p:
                h(r)
    ts = [threading.Thread(target=work, args=(p,)) for p in parts]
    t = time.perf_counter()
    for x in ts:
        x.start()
    for x in ts:
        x.join()
    return time.perf_counter() - t

for row_bytes, n in ((458752, 64), (150528, 192), (3072, 8192)):
    buf = rng.integers(0, 256, row_bytes * n, dtype=np.uint8).reshape(n, row_bytes)
    rows = [buf[i] for i in range(n)]
    reps = max(1, int(2e9 // buf.nbytes))
    for name, h in cands.items():
        res = {}
        for threads in (1, 2):
            ws = [run(h, rows, threads, reps) for _ in range(5)]
            gbs = [buf.nbytes * reps / w / 1e9 for w in ws]
            res[threads] = (statistics.median(gbs), min(gbs), max(gbs))
        print(
            f"| {name} | {row_bytes:,} B | {res[1][0]:.1f} ({res[1][1]:.1f}-{res[1][2]:.1f}) | {res[2][0]:.1f} "
            f"({res[2][1]:.1f}-{res[2][2]:.1f}) | {res[2][0] / res[1][0]:.2f}x |",
            flush=True,
        )
