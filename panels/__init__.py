"""User interface: the scene settings (panels.settings), the N-panel (panels.main) and the
add-on preferences (panels.preferences)."""
