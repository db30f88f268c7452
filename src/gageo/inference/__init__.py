"""Inference on the user's own image pairs: load a checkpoint (``gageo.weights.load_network``), describe the pairs
(``requests``), predict and write JSON / JSONL results, mask PNGs and overlays (``predictor``); the Hydra
entry point is ``src/predict.py`` (``gageo.inference.cli.run_predict``)."""

from gageo.inference.errors import CheckpointMismatchError, PredictError, PredictInputError
from gageo.inference.prediction import Prediction, encode_rle, heading_from_rotation
from gageo.inference.predictor import Predictor
from gageo.inference.requests import PairRequest, make_request, read_pair_list, validate_request
from gageo.weights import LoadedNetwork, load_network

__all__ = [
    "CheckpointMismatchError", "LoadedNetwork", "PairRequest", "PredictError", "PredictInputError", "Prediction",
    "Predictor",
    "encode_rle", "heading_from_rotation", "load_network", "make_request", "read_pair_list", "validate_request",
]
