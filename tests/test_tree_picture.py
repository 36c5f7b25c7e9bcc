"""Search-tree pictures: the layout on a hand-made tree, and a drawn tree from a real search."""

import jax
import numpy as np

from search import tree_picture
from search.planners import PlannerHParams

# root 0 -> children 1 (candidate 5), 2 (candidate 1); node 1 -> 3 (candidate 0), 4 (candidate 2); slot 5 unused
PARENT = np.array([-1, 0, 0, 1, 1, -1])
ACTION = np.array([-1, 5, 1, 0, 2, -1])
USED = np.array([True, True, True, True, True, False])


def test_layout_orders_children_by_candidate_and_centres_parents():
    x = tree_picture.layout(PARENT, ACTION, USED)
    # depth-first leaf order by candidate index: 2 (cand 1) first, then node 1's leaves 3, 4
    np.testing.assert_allclose(x[[2, 3, 4]], [1 / 6, 3 / 6, 5 / 6])
    np.testing.assert_allclose([x[1], x[0]], [0.5 * (x[3] + x[4]), 0.5 * (x[2] + x[1])])
    assert np.isnan(x[5])


def test_draw_tree_marks_the_chosen_child():
    s = dict(parent=PARENT, action_index=ACTION, depth=np.array([0, 1, 1, 2, 2, 0]), used=USED,
             visits=np.array([4, 3, 1, 1, 1, 0]), reward=np.array([0.2, 0.5, 0.3, 0.9, 0.4, 0.0]),
             best=np.array([0.9, 0.9, 0.3, 0.9, 0.4, -np.inf]), chosen=np.int32(1))
    img = tree_picture.draw_tree(s, "t", width=400)
    assert img.shape == (46 + 36 + 2 * 90 + 16, 400, 3)  # 3 levels
    other = tree_picture.draw_tree(dict(s, chosen=np.int32(2)), "t", width=400)
    assert (img != other).any()  # the white ring moved


def test_planner_tree_summary_matches_its_search():
    from test_search_planners import CROWDED, _planner

    obs, active = CROWDED
    out = _planner("vft")(None, jax.random.key(0), obs, active, 0, PlannerHParams.vft())
    t = jax.tree.map(np.asarray, out.info["tree"])
    used = t["used"].astype(bool)
    assert used[0] and t["parent"][0] == -1 and (t["parent"][used][1:] >= 0).all()
    assert t["visits"][0] == t["visits"][t["parent"] == 0].sum()  # every visit passes a root child
    assert t["parent"][t["chosen"]] == 0
    assert t["best"][t["chosen"]] == float(out.info["value"])
    img = tree_picture.draw_tree(t, "crowded")
    assert img.shape[1] == 1200 and img.max() == 255
