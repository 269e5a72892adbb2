"""Stage 2 of the pipeline: the other agents' futures and the ego's candidate plans."""

from sparq.planning.lanegraph import Chain, ChainBatch, LaneGraph, lane_graph
from sparq.planning.plans import PLAN_COLUMNS, PLAN_DIM, Plans
from sparq.planning.predict import PredictorConfig, predict_agent_state, predict_agents, predict_states
from sparq.planning.tree import (
    KIND_COMFORT_STOP, KIND_CONSTANT_SPEED, KIND_LANE, KIND_PADDING, TreeConfig, TreePlans, build_tree,
    hermite_edges,
)
