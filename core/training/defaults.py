"""What a user starts from per style, in the panel, the demo and the batch (no imports: the
add-on's settings read it before the dependencies are installed)."""

# Measured on 2 CPU cores (README): a sketch, whose strokes start on the guidance's feature
# lines and only settle, in about a minute; six cubics let one stroke follow a long feature
# round its corners (an eye socket, a brow's V, a groove from pole to pole): inner recall 0.42 -> 0.58
# on Suzanne, 0.41 -> 0.70 on the gourd (3 -> 6; at 8 Suzanne's fell to 0.57 and its
# contour precision under 0.95).
STYLE_DEFAULTS = {"sketch": dict(n_paths=64, steps=150, segments=6), "icon": dict(n_paths=64, steps=600)}
