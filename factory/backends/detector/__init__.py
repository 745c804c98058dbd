"""The Faster R-CNN detector: backbones, model, training data, the train/predict engine, checkpoints, evaluation."""
