"""Producer pipeline: clips → masks → crops → SfM rotations → release (heavy dependencies)."""
