"""Inference with a trained model: photos or dataset splits to volumes, meshes and previews."""
