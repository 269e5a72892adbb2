"""The scene model: validation, edits, frames and exact serialisation."""

import numpy as np
import pytest

from sparq.scene import (
    HEADING, PEDESTRIAN, VEHICLE, VX, VY, X, Y, MapData, Scene, SceneValidationError, wrap_angle,
)
from sparq.scenes.handmade import make_scene, straight_road


@pytest.fixture()
def scene() -> Scene:
    m = straight_road(2, breaks=[25.0])
    return make_scene(m, (3.0, 1.0, 0.3, 12.0),
                      agents=[((30.0, 0.0, 0.0, 0.0), VEHICLE), ((20.0, 3.5, 0.1, 10.0), VEHICLE),
                              ((40.0, -4.0, 1.57, 1.2, 0.6, 0.6), PEDESTRIAN)],
                      red_lanes=[0, 1])


def test_round_trip_is_exact(scene, tmp_path):
    back = Scene.from_bytes(scene.to_bytes())
    assert back.equals(scene)
    for k, v in scene.to_arrays().items():
        assert back.to_arrays()[k].dtype == v.dtype, k
    path = tmp_path / "s.npz"
    scene.save(path)
    assert Scene.load(path).equals(scene)
    assert not list(tmp_path.glob("*.tmp"))


def test_serialised_bytes_need_no_pickle(scene):
    import io
    with np.load(io.BytesIO(scene.to_bytes()), allow_pickle=False) as z:
        assert all(z[k].dtype != object for k in z.files)


def test_remove_and_add_agent(scene):
    r = scene.remove_agent(1)
    assert r.num_agents == 2 and list(r.agents_id) == [0, 2]
    assert r.map is scene.map  # edits share the map
    a = r.add_agent([50.0, 0.0, 0.0, 5.0, 0.0, 4.5, 1.9], VEHICLE)
    assert a.num_agents == 3 and a.agents_id[-1] == 3
    hist = a.agents[-1]
    # Constant-velocity history ending at the given state.
    np.testing.assert_allclose(hist[-1, :2], [50.0, 0.0])
    np.testing.assert_allclose(np.diff(hist[:, X]) / a.dt, 5.0)
    assert scene.num_agents == 3  # the original is unchanged
    with pytest.raises(IndexError):
        scene.remove_agent(7)


def test_ego_frame_puts_ego_at_origin_heading_x(scene):
    e = scene.to_ego_frame()
    np.testing.assert_allclose(e.ego[-1, [X, Y, HEADING]], 0.0, atol=1e-12)
    np.testing.assert_allclose(e.ego[-1, VX], scene.ego_speed, atol=1e-9)
    np.testing.assert_allclose(e.ego[-1, VY], 0.0, atol=1e-9)
    # Distances are preserved, for agents and map alike.
    d0 = np.linalg.norm(scene.agents[:, -1, :2] - scene.ego[-1, :2], axis=1)
    d1 = np.linalg.norm(e.agents[:, -1, :2], axis=1)
    np.testing.assert_allclose(d0, d1, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(np.diff(e.map.lane_xy, axis=0), axis=1),
                               np.linalg.norm(np.diff(scene.map.lane_xy, axis=0), axis=1), atol=1e-9)
    np.testing.assert_allclose(e.frame_origin, [3.0, 1.0, 0.3])
    # Relative headings are preserved.
    np.testing.assert_allclose(wrap_angle(e.agents[:, -1, HEADING] - (scene.agents[:, -1, HEADING] - 0.3)), 0,
                               atol=1e-12)


def test_arrays_are_read_only(scene):
    with pytest.raises(ValueError):
        scene.agents[0, 0, 0] = 1.0
    with pytest.raises(ValueError):
        scene.map.lane_xy[0, 0] = 1.0


@pytest.mark.parametrize("field,mutate,needle", [
    ("ego", lambda d: d.__setitem__("ego", d["ego"][:, :5]), "ego"),
    ("agents", lambda d: d["agents"].__setitem__((0, 0, 0), np.nan), "agents: contains NaN"),
    ("agents_valid", lambda d: d.__setitem__("agents_valid", d["agents_valid"][:, :3]), "agents_valid"),
    ("agents_type", lambda d: d["agents_type"].__setitem__(0, 9), "agents_type"),
    ("agents_id", lambda d: d["agents_id"].__setitem__(1, 0), "agents_id: ids must be unique"),
    ("route", lambda d: d.__setitem__("route", np.array([99])), "route"),
    ("speed", lambda d: d["agents"].__setitem__((1, slice(None), VX), 120.0), "agents: speed"),
    ("size", lambda d: d["agents"].__setitem__((1, slice(None), 5), 460.0), "cm given"),
    ("lane_width", lambda d: d["map.lane_width"].__setitem__(0, -1.0), "map.lane_width"),
    ("speed_limit", lambda d: d["map.lane_speed_limit"].__setitem__(0, 50.0 / 0.036), "map.lane_speed_limit"),
    ("offsets", lambda d: d["map.lane_offsets"].__setitem__(-1, 3), "map.lane_offsets"),
    ("light", lambda d: d["light_state"].__setitem__((0, 0), 7), "light_state"),
])
def test_validation_names_the_field(scene, field, mutate, needle):
    d = {k: np.array(v, copy=True) for k, v in scene.to_arrays().items()}
    mutate(d)
    with pytest.raises(SceneValidationError, match=needle.replace("(", r"\(")):
        Scene.from_arrays(d)


def test_missing_key_is_named(scene):
    d = dict(scene.to_arrays())
    del d["agents_valid"]
    with pytest.raises(SceneValidationError, match="agents_valid"):
        Scene.from_arrays(d)


def test_map_from_lists_links_predecessors():
    m = straight_road(1, breaks=[0.0, 50.0])
    assert m.num_lanes == 3
    assert list(m.successors(0)) == [1] and list(m.predecessors(1)) == [0]
    assert np.all(np.linalg.norm(np.diff(m.lane(0), axis=0), axis=1) <= 1.0 + 1e-9)
    with pytest.raises(SceneValidationError, match="map.lane_offsets"):
        MapData.from_lists(lanes=[np.zeros((1, 2))], lane_width=[3.5], lane_speed_limit=[10.0])


def test_ego_frame_is_a_valid_scene_equal_to_the_checked_construction(scene):
    """to_ego_frame skips the re-validation of a rigid transform: its result equals the checked
    construction from the same arrays, and its arrays are read-only."""
    from sparq.scene.model import Scene

    ego = scene.to_ego_frame()
    checked = Scene.from_arrays(ego.to_arrays())
    for k, v in checked.to_arrays().items():
        got = ego.to_arrays()[k]
        assert got.dtype == v.dtype and got.shape == v.shape, k
        np.testing.assert_array_equal(got, v)
        if isinstance(got, np.ndarray) and got.ndim:
            assert not got.flags.writeable, k
