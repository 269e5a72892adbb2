"""Stage 2 of the pipeline: the other agents' futures and the ego's candidate plans."""

from sparq.planning.lanegraph import Chain, ChainBatch, LaneGraph, lane_graph
from sparq.planning.plans import PLAN_COLUMNS, PLAN_DIM, Plans
from sparq.planning.predict import PredictorConfig, predict_agent_state, predict_agents, predict_states
