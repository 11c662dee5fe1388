"""Looking up this add-on's preferences: below the operators that read them and the panel
that draws them, so neither layer reaches up for it."""
from __future__ import annotations

import bpy

ADDON_PACKAGE = __package__.rsplit(".", 1)[0]


def get_preferences(context=None):
    """This add-on's preferences, or None when it is imported without being enabled."""
    context = context or bpy.context
    addon = context.preferences.addons.get(ADDON_PACKAGE)
    return addon.preferences if addon else None
