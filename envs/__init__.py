"""envs — see DESIGN.md (being built)."""
