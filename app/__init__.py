"""The hordewatch service: FastAPI, its learners and workers, over the pure-numpy ``engine``.

BLAS (numpy's OpenBLAS) runs single-threaded in every process that imports the service, unless
the environment already says how many threads it may use (``OPENBLAS_NUM_THREADS``): the
service's parallelism is its learners, workers and servers, and the one BLAS call of the
learning path (the batched encoding's float32 products, 64 readings x 108 sensors x 4,000
prototypes) is too small to split. Threaded, it spun on the core that the server and the other
learners were using: 311 against 95 us of encoding per reading (``HordePipeline.learn_batch``
over 1,500 MPL readings at the default engine size, cProfile, two runs each, on this project's
2-core machine with other work on it). ``bench/engine.py`` pins BLAS the same way. The variables
must be set before numpy is loaded, hence here: ``hordewatch`` imports this package first.
"""

import os

for _variable in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")
