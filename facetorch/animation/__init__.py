"""Animation: the trellis over training mouths, the parent (face) fits, rendering of face parameters."""
