"""User actions: Generate / Cancel (operators.generate), dependency installation
(operators.dependencies), Export SVG (operators.export), Import / Export PLY (operators.ply),
Bake visibility (operators.bake), Convert to Grease Pencil (operators.pencil). Each module exposes ``CLASSES`` and, where it owns
handlers, ``register()`` / ``unregister()``; the package root wires them up."""
