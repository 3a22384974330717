"""Data readers/writers and the simulator (imported as ``vio_datasets``).

This package reads and writes the sequence folder of shared/FORMATS.md (EuRoC ASL layout
plus exposure.csv, tracks.csv, sequence.csv) and simulates such folders with injectable
timing effects. It knows nothing about estimation. It is deliberately NOT importable as
``datasets`` so that a user's Hugging Face ``datasets`` keeps working next to it.
"""
from .types import (  # noqa: F401
    CameraCalib, CameraFrames, GroundTruth, ImuCalib, ImuData, Sequence, Tracks,
)
from .errors import VioError, SequenceError  # noqa: F401
