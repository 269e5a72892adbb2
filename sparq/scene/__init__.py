"""Stage 0 of the pipeline: the scene model and the map geometry every later stage uses."""

from sparq.scene.model import (
    AGENT_TYPES, CYCLIST, HEADING, LANE_BOUNDARY, LENGTH, LIGHT_GREEN, LIGHT_RED, LIGHT_STATES,
    LIGHT_UNKNOWN, LIGHT_YELLOW, NO_LANE, PEDESTRIAN, ROAD_EDGE, STATE_COLUMNS, STATE_DIM, STATIC,
    VEHICLE, VX, VY, WIDTH, X, Y, MapData, Scene, SceneValidationError, last_valid_step, transform_states,
    wrap_angle,
)

__all__ = [
    "AGENT_TYPES", "CYCLIST", "HEADING", "LANE_BOUNDARY", "LENGTH", "LIGHT_GREEN", "LIGHT_RED",
    "LIGHT_STATES", "LIGHT_UNKNOWN", "LIGHT_YELLOW", "NO_LANE", "PEDESTRIAN", "ROAD_EDGE",
    "STATE_COLUMNS", "STATE_DIM", "STATIC", "VEHICLE", "VX", "VY", "WIDTH", "X", "Y", "MapData",
    "Scene", "SceneValidationError", "last_valid_step", "transform_states", "wrap_angle",
]
