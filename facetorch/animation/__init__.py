"""Animation: the trellis over training mouths, leaf regions, the parent (face) fits, rendering of face parameters."""
