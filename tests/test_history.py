import numpy as np

from oppo_sb import ContextBuffer


def test_push_keeps_the_last_k_steps_right_aligned():
    buf = ContextBuffer.empty(1, 3, 1, 1)
    for t in range(5):
        buf.push(np.array([[float(t)]]))
        buf.record(np.array([[10.0 + t]]))
    assert buf.observations[0, :, 0].tolist() == [2.0, 3.0, 4.0]
    assert buf.actions[0, :, 0].tolist() == [12.0, 13.0, 14.0]
    assert buf.timesteps[0].tolist() == [2, 3, 4]
    assert buf.mask.all()


def test_mask_marks_only_real_steps():
    buf = ContextBuffer.empty(2, 4, 1, 1)
    buf.push(np.zeros((2, 1)))
    buf.push(np.zeros((2, 1)))
    assert buf.mask.tolist() == [[False, False, True, True]] * 2


def test_clear_resets_only_the_marked_rows():
    buf = ContextBuffer.empty(2, 3, 1, 1)
    buf.push(np.ones((2, 1)))
    buf.clear(np.array([True, False]))
    buf.push(np.full((2, 1), 2.0))
    assert buf.lengths.tolist() == [1, 2]
    assert buf.timesteps[:, -1].tolist() == [0, 1]
    assert buf.observations[0, :, 0].tolist() == [0.0, 0.0, 2.0]


def test_from_state_copies():
    buf = ContextBuffer.empty(1, 2, 1, 1)
    state = buf.as_state()
    copy = ContextBuffer.from_state(state)
    copy.push(np.ones((1, 1)))
    assert state[3][0] == 0
