"""The towel tasks: the pinch grasp on the simulated FR3, the success detectors on hand-made
towel states (their measures re-derived from the geometry of a fold), and the box task's expert."""

import math
from dataclasses import replace

import mujoco
import numpy as np
import pytest

from helpers import expert_wins
from mori.envs.fr3_env import Fr3Env
from mori.tasks import make_task
from mori.tasks.base import toward
from mori.tasks.towel_box import (
    BOX_XY,
    DROP_Z,
    HANDLE_HALF,
    INNER_HALF,
    LID_ASIDE_XY,
    LID_HALF,
    LID_REST_Z,
)
from mori.tasks.towel_fold import PLACE_ABOVE, TOWEL
from mori.tasks.towel_moves import SUBPHASES, Move, MoveExpert


@pytest.fixture(scope="module")
def fold_env():
    env = Fr3Env(make_task("towel_fold"))
    yield env
    env.close()


@pytest.fixture(scope="module")
def box_env():
    env = Fr3Env(make_task("towel_box"))
    yield env
    env.close()


def _drive(env, target, grip, steps):
    obs = None
    for _ in range(steps):
        obs, *_ = env.step(toward(env.view(), target, grip=grip))
    return obs


def test_closing_fingers_pinch_the_vertex_between_them_and_opening_lets_go(fold_env):
    env, towel = fold_env, fold_env.task.towel
    obs, _ = env.reset(seed=0)
    assert obs["object"].shape == (env.task.object_state_dim,)
    corner = towel.vertex(TOWEL.count - 1, 0)
    pick = towel.pick_point(env.driver.data, (corner,))
    _drive(env, pick + (0, 0, 0.05), 1.0, 25)
    _drive(env, pick, 1.0, 10)
    assert len(towel.pinched(env.driver.data)) == 0  # open fingers hold nothing
    _drive(env, pick, -1.0, 10)
    assert towel.pinched(env.driver.data).tolist() == [corner]
    offset = towel.positions(env.driver.data)[corner] - env.view().tcp_pos
    obs = _drive(env, pick + (0, 0, 0.06), -1.0, 10)
    # The held corner keeps its offset from the TCP while the hand lifts it 6 cm.
    lifted = towel.positions(env.driver.data)[corner]
    assert lifted[2] > 0.05
    np.testing.assert_allclose(lifted - env.view().tcp_pos, offset, atol=0.005)
    assert obs["object"][-1] == 1  # the observation says how many vertices are held
    _drive(env, env.view().tcp_pos, 1.0, 10)
    assert len(towel.pinched(env.driver.data)) == 0
    assert towel.positions(env.driver.data)[corner][2] < 0.01  # it fell back


def test_closed_fingers_arriving_on_the_towel_take_nothing(fold_env):
    env, towel = fold_env, fold_env.task.towel
    env.reset(seed=1)
    pick = towel.pick_point(env.driver.data, (towel.vertex(0, 0),))
    _drive(env, pick + (0, 0, 0.05), -1.0, 25)  # fingers closed on the way
    _drive(env, pick, -1.0, 10)
    assert len(towel.pinched(env.driver.data)) == 0


def _folded(flat: np.ndarray, side: float, folds: int) -> np.ndarray:
    """The vertices after folding the x > side/2 half onto the other (folds >= 1), then the
    y > side/2 half (folds == 2), each upper layer 6 mm above the one below."""
    x = flat.copy()
    lo = flat[:, :2].min(axis=0)
    for axis in range(folds):
        u = x[:, axis] - lo[axis]
        upper = u > side / 2 + 1e-9
        x[upper, axis] = lo[axis] + side - u[upper]
        x[upper, 2] += 0.006 * 2**axis
    return x


def _set_towel(env, positions):
    env.task.towel.set_positions(env.driver.model, env.driver.data, positions)
    mujoco.mj_forward(env.driver.model, env.driver.data)


def test_the_fold_detector_on_hand_made_towels(fold_env, rng):
    env, task = fold_env, fold_env.task
    env.reset(seed=2)
    flat = task.towel.positions(env.driver.data)
    L = TOWEL.size
    cases = {0: (L * math.sqrt(2), 1.0), 1: (L, 0.5), 2: (0.0, 0.25)}
    for folds, (spread, ratio) in cases.items():
        _set_towel(env, _folded(flat, L, folds))
        m = task.fold_measures(env.driver.data)
        assert m["corner_spread"] == pytest.approx(spread, abs=1e-6)
        assert m["footprint_ratio"] == pytest.approx(ratio, abs=1e-6)
        assert task.success(env.view()) == (folds == 2)
        assert task.stage(env.view()) == (0, 1, 3)[folds]  # let go of: the last stage
    # A double fold a few millimetres off still counts; one corner left out does not.
    noisy = _folded(flat, L, 2) + rng.normal(0.0, 0.003, flat.shape) * [1, 1, 0]
    _set_towel(env, noisy)
    assert task.success(env.view())
    noisy[task.towel.corners[3], 0] += 0.06
    _set_towel(env, noisy)
    assert not task.success(env.view())
    # Folded but still in the hand: not done.
    _set_towel(env, _folded(flat, L, 2))
    env.driver.data.eq_active[task.towel._eq[task.towel.corners[0]]] = 1
    assert not task.success(env.view())
    assert task.stages[task.stage(env.view())] == "folded twice"


def _set_lid(env, xy, z, tilt=0.0):
    task, data = env.task, env.driver.data
    a = task._lid_qadr
    data.qpos[a : a + 7] = (*xy, z, math.cos(tilt / 2), math.sin(tilt / 2), 0.0, 0.0)
    mujoco.mj_forward(env.driver.model, data)


def test_the_box_detector_on_hand_made_states(box_env):
    env, task = box_env, box_env.task
    env.reset(seed=0)
    flat = task.towel.positions(env.driver.data)
    # The towel moved into the box, 1 cm above its bottom; then half of it over the wall.
    inside = flat - flat.mean(axis=0) + (*BOX_XY, 0.02)
    _set_towel(env, inside)
    assert task.inside_fraction(env.driver.data) == 1.0
    _set_lid(env, BOX_XY, LID_REST_Z)
    assert task.success(env.view())
    _set_lid(env, LID_ASIDE_XY, 0.006)
    assert not task.success(env.view())
    _set_lid(env, (BOX_XY[0] + 0.03, BOX_XY[1]), LID_REST_Z)  # 3 cm off the axis
    assert not task.success(env.view())
    _set_lid(env, BOX_XY, LID_REST_Z + 0.01, tilt=math.radians(10))
    assert not task.success(env.view())
    _set_lid(env, BOX_XY, LID_REST_Z)
    over = inside + (INNER_HALF + 0.005, 0.0, 0.0)  # 3 of its 5 columns past the wall
    _set_towel(env, over)
    assert task.inside_fraction(env.driver.data) == pytest.approx(0.4)
    assert not task.success(env.view())


OPEN_HAND = 0.08


def _hand(view, tcp, width=OPEN_HAND):
    """The view with the TCP and the finger width set by hand (sync reads both)."""
    return replace(view, tcp_pos=np.asarray(tcp, float), gripper_width=width)


def test_the_box_expert_reads_the_stage_off_the_scene(box_env):
    # What the simulated human relies on: someone else did a sub-goal by another path.
    env, task, data = box_env, box_env.task, box_env.driver.data
    env.reset(seed=0)
    flat = task.towel.positions(data)
    expert = task.expert(np.random.default_rng(0))
    away = (0.5, 0.0, 0.3)
    expert.sync(_hand(env.view(), away))
    assert expert.phase == 0  # nothing done: the lid comes off first
    handle = task.handle_pos(data)
    expert.sync(_hand(env.view(), handle, 2 * HANDLE_HALF[1]))
    assert expert.phase == 3  # closed on the handle: carry the lid to the floor
    np.testing.assert_allclose(expert.waypoints[-1][:2], LID_ASIDE_XY)
    _set_lid(env, LID_ASIDE_XY, LID_HALF[2])
    expert.phase = 4
    expert.sync(_hand(env.view(), task.handle_pos(data)))
    assert expert.phase == 4  # letting go of the lid it has just set down
    expert.phase = 0
    expert.sync(_hand(env.view(), away))
    assert expert.phase == SUBPHASES  # the lid is off: on to the towel
    pick = task.towel.pick_point(data, (task.center,))
    expert.sync(_hand(env.view(), pick + (0.005, 0.0, 0.03)))
    assert expert.phase == SUBPHASES + 1  # over the centre another way: down onto it
    data.eq_active[task.towel._eq[task.center]] = 1
    expert.sync(_hand(env.view(), pick, 0.0))
    assert expert.phase == SUBPHASES + 3  # pinched: carry it over the box
    np.testing.assert_allclose(expert.waypoints[-1], (*BOX_XY, DROP_Z))
    inside = flat - flat.mean(axis=0) + (*BOX_XY, 0.02)
    _set_towel(env, inside)  # and let go of
    expert.phase = SUBPHASES
    expert.sync(_hand(env.view(), away))
    assert expert.phase == 2 * SUBPHASES  # the towel is in: the lid back on
    _set_lid(env, BOX_XY, LID_REST_Z)
    expert.sync(_hand(env.view(), away))
    assert expert.phase == 3 * SUBPHASES  # all done: up and out of the way
    # Forward only: the expert is never sent back to a move it has made.
    _set_towel(env, flat)
    expert.phase = 2 * SUBPHASES
    expert.sync(_hand(env.view(), away))
    assert expert.phase == 2 * SUBPHASES


def test_the_fold_expert_reads_the_stage_off_the_scene(fold_env):
    env, task, data = fold_env, fold_env.task, fold_env.driver.data
    env.reset(seed=0)
    towel, m = task.towel, TOWEL.count - 1
    flat = towel.positions(data)
    expert = task.expert(np.random.default_rng(0))
    away = (0.5, 0.0, 0.3)
    expert.sync(_hand(env.view(), away))
    assert expert.phase == 0
    corner, onto = towel.vertex(m, 0), towel.vertex(0, 0)
    data.eq_active[towel._eq[corner]] = 1
    expert.sync(_hand(env.view(), towel.pick_point(data, (corner,)), 0.0))
    assert expert.phase == 3  # the first corner in the hand: swing it over
    np.testing.assert_allclose(expert.waypoints[-1], flat[onto] + (0.0, 0.0, PLACE_ABOVE))
    one_corner = flat.copy()
    one_corner[corner] = flat[onto] + (0.0, 0.0, 0.006)
    _set_towel(env, one_corner)  # and let go of
    expert.phase = 0
    expert.sync(_hand(env.view(), away))
    assert expert.phase == SUBPHASES  # on to the second corner
    _set_towel(env, _folded(flat, TOWEL.size, 1))
    expert.sync(_hand(env.view(), away))
    assert expert.phase == 3 * SUBPHASES  # the first fold done: on to the second
    _set_towel(env, _folded(flat, TOWEL.size, 2))
    expert.sync(_hand(env.view(), away))
    assert expert.phase == 5 * SUBPHASES  # both folds done


def test_the_box_expert_solves_seeded_episodes(box_env):
    # Two episodes here; the 20-episode rate is `mori bench env --task towel_box
    # --expert-episodes 20`.
    assert expert_wins(box_env, range(2)) == 2


def test_the_fold_expert_double_folds_seeded_towels(fold_env):
    # Two episodes here; the 20-episode rate is `mori bench env --task towel_fold
    # --expert-episodes 20`.
    assert expert_wins(fold_env, range(2)) == 2


def test_a_stack_that_came_apart_is_picked_at_its_first_vertex(fold_env):
    # Two corners meant to lie on each other: at 3 cm apart their mean is 1.5 cm from both,
    # out of the pads' reach (PINCH_RADIUS_XY) of either, so a pick there would take nothing.
    # The pinch is closed by hand at the pick point on the set state (no time passes).
    env, towel = fold_env, fold_env.task.towel
    model, data, m = env.driver.model, env.driver.data, TOWEL.count - 1
    first, second = towel.vertex(0, m), towel.vertex(m, m)
    for apart, both in ((0.03, False), (0.006, True)):
        env.reset(seed=0)
        x = towel.positions(data)
        x[second] = x[first] + (apart, 0.0, 0.006)
        _set_towel(env, x)
        pick = towel.pick_point(data, (first, second))
        aim = x[[first, second]].mean(axis=0) if both else x[first]
        np.testing.assert_allclose(pick[:2], aim[:2], atol=1e-9)
        towel.update_pinch(model, data, pick, 0.08)  # open
        towel.update_pinch(model, data, pick, 0.0)  # closed at the pick point
        held = set(towel.pinched(data).tolist())
        assert held == ({first, second} if both else {first}), (apart, held)
        towel.update_pinch(model, data, pick, 0.08)


def test_the_move_expert_goes_on_after_empty_picks(fold_env):
    # A pick point with no cloth under it: the fingers close on nothing each time; after
    # MAX_TRIES the expert goes on to the next move instead of trying for ever.
    env, towel = fold_env, fold_env.task.towel
    env.reset(seed=0)
    corner = towel.vertex(TOWEL.count - 1, 0)
    bare = np.array([0.35, 0.2, 0.013])
    nothing = Move(
        pick=lambda view: bare,
        place=lambda view: bare + (0.05, 0.0, 0.0),
        holding=lambda view: towel.holds_any(view.data, (corner,)),
    )
    real = Move(
        pick=lambda view: towel.pick_point(view.data, (corner,)),
        place=lambda view: towel.positions(view.data)[towel.vertex(0, 0)] + (0, 0, 0.015),
        holding=lambda view: towel.holds_any(view.data, (corner,)),
    )
    expert = MoveExpert((nothing, real), np.random.default_rng(0), 0.0)
    for _ in range(300):
        env.step(expert(env.view()))
        if expert.phase >= SUBPHASES:
            break
    assert expert.phase >= SUBPHASES  # on to the real move
    assert expert.tries == {0: MoveExpert.MAX_TRIES}
    assert len(towel.pinched(env.driver.data)) == 0


def test_the_fold_expert_closes_its_fingers_while_it_still_descends(fold_env):
    # Written to be imitated: the close is a stretch of the path, not one state at the pick
    # point where the arm's label is zero (a copy then stands there with open fingers).
    env, towel = fold_env, fold_env.task.towel
    env.reset(seed=0)
    expert = env.task.expert(np.random.default_rng(0))
    corner = towel.vertex(TOWEL.count - 1, 0)
    pick = towel.pick_point(env.driver.data, (corner,))
    closing_above, at_pick_open = [], 0
    for _ in range(80):
        view = env.view()
        action = expert(view)
        above = view.tcp_pos[2] - pick[2]
        if action[6] <= -0.5 and view.gripper_width > 0.07:  # the fingers still open
            closing_above.append(above)
        if abs(above) < MoveExpert.POS_TOL and action[6] >= 0.5:
            at_pick_open += 1
        env.step(action)
        if towel.holds_any(env.driver.data, (corner,)):
            break
    assert towel.holds_any(env.driver.data, (corner,))
    assert max(closing_above) > MoveExpert.POS_TOL  # the close began on the way down
    assert at_pick_open == 0  # never open at the pick point
