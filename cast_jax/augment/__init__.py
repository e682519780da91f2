"""The CAST augmentation pipeline: atomic decomposition, labeling stages and counterfactual generation."""
