"""safety_gpu — see DESIGN.md (being built)."""
