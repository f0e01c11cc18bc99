import numpy as np

from app.simulator import CHUNK_SECONDS, simulated_frames
from engine.mpl import STEP_SECONDS, MPLSession


def test_the_demo_device_streams_one_continuous_session_across_chunks():
    chunk_steps = int(CHUNK_SECONDS / STEP_SECONDS)
    first, second = simulated_frames(seed=4, chunk=0), simulated_frames(seed=4, chunk=1)
    session = MPLSession(duration_s=2 * CHUNK_SECONDS, seed=4).generate()
    frames = first + second
    assert [f.seq for f in frames] == list(range(2 * chunk_steps))
    np.testing.assert_array_equal(np.array([f.values for f in frames]), session.values[: 2 * chunk_steps])
    np.testing.assert_array_equal([f.t for f in frames], session.times[: 2 * chunk_steps])
