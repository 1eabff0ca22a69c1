"""Loaders for released expert checkpoints (safetensors, single file, sharded or a folder)."""
