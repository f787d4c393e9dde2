"""knife_net — see DESIGN.md (being built)."""
