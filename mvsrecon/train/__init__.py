"""Training MVSFormer (both variants) with the official recipe; checkpoints export with official keys.

``train(load_config("dtu-mvsformer", ["data.root=/data/dtu"]), "runs/dtu")`` trains;
``train(..., resume=True)`` continues a run exactly. Pieces: ``datasets`` (DTU, BlendedMVS,
synthetic readers), ``sampler`` (multi-scale batch plan), ``crop`` / ``augment`` / ``batch``
(sample loading), ``loss`` (official "ce" loss on the model's training-mode output),
``schedule`` (AdamW groups, warm-up + cosine), ``checkpoint`` and ``loop``.
"""
from .checkpoint import export_model, load_training_state, official_state_dict
from .config import (PRESETS, AugmentConfig, DataConfig, OptimConfig, ScaleConfig, TrainConfig, TrainOptions,
                     config_from_dict, load_config)
from .datasets import (BlendedTrainingSet, DTUTrainingSet, SampleRef, SyntheticTrainingSet, TrainingSet,
                       open_training_set)
from .loop import TrainingError, TrainSummary, train
from .loss import cascade_loss, hypothesis_targets, stage_ce_loss
from .sampler import BatchPlan, MultiScaleSampler, candidate_sizes

__all__ = ["train", "TrainSummary", "TrainingError", "TrainConfig", "TrainOptions", "DataConfig", "ScaleConfig",
           "AugmentConfig", "OptimConfig", "PRESETS", "load_config", "config_from_dict", "open_training_set",
           "TrainingSet", "DTUTrainingSet", "BlendedTrainingSet", "SyntheticTrainingSet", "SampleRef",
           "MultiScaleSampler", "BatchPlan", "candidate_sizes", "cascade_loss", "stage_ce_loss",
           "hypothesis_targets", "export_model", "official_state_dict", "load_training_state"]
