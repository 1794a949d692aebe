"""The method side: the CollabVLA network (backbone, gated LoRA experts, heads, action expert)."""
