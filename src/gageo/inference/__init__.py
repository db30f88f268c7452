"""Inference on the user's own image pairs: load a checkpoint (``gageo.weights.load_network``), describe the pairs
(``requests``), run them through the one inference path of every front end (``pipeline``: prepare, forward,
decode into a ``PairAnswer``), predict and write JSON / JSONL results, mask PNGs and overlays (``predictor``); the
Hydra entry point is ``src/predict.py`` (``gageo.inference.cli.run_predict``)."""

from gageo.inference.errors import CheckpointMismatchError, PredictError, PredictInputError
from gageo.inference.network import LoadedNetwork, check_state_fits, load_network, resolve_device
from gageo.inference.pipeline import InferencePipeline, PairAnswer, prepare_pair
from gageo.inference.prediction import Prediction, encode_rle, heading_from_rotation
from gageo.inference.predictor import Predictor
from gageo.inference.requests import PairRequest, make_request, read_pair_list, validate_request

__all__ = [
    "CheckpointMismatchError", "InferencePipeline", "LoadedNetwork", "PairAnswer", "PairRequest", "PredictError",
    "PredictInputError", "Prediction", "Predictor", "check_state_fits", "encode_rle", "heading_from_rotation",
    "load_network", "make_request", "prepare_pair", "read_pair_list", "resolve_device", "validate_request",
]
