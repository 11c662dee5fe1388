"""The intersection lines of a result's contour layer (its *Intersections* setting): where
its guidance cuts the other meshes that hide it (``core.visibility.intersections``).

They are view independent, so they are computed once per guidance geometry and placement
(cached under the driver's occluder key, like the guidance's BVH and contour extractor)
and, per instance of the scene, once per ``Instance`` the scene's occluder keeps
(``scene.occluders``: a new one only when that object's geometry or matrix changed). Each
camera then projects them and cuts them where something hides them, as the layer's contours.
"""
from __future__ import annotations

import numpy as np

__all__ = ["curves", "layer_lines", "clear"]

_curves: dict[tuple, object] = {}  # guidance occluder key -> IntersectionCurves


def clear() -> None:
    _curves.clear()


def curves(obj, key, guidance, blocker, frame) -> list[np.ndarray]:
    """The intersection curves of result ``obj``'s guidance (``guidance``: its caster in the
    result's space, cached under the occluder ``key``) with what else hides it (``blocker``:
    the scene in the result's space, ``scene.occluders.blocker_for``, or None), mapped into
    the layer's space by the inverse of ``frame`` (``driver.contour_frame``); none when
    *Intersections* is off."""
    if not obj.dream3dvg.show_intersections or blocker is None:
        return []
    found = _curves.get(key)
    if found is None:
        from ..core.visibility.intersections import IntersectionCurves

        for old in [k for k in _curves if k[0] == key[0]]:
            del _curves[old]
        found = _curves[key] = IntersectionCurves(guidance)
    lines = found(blocker.occluder.instances, blocker.to_world)
    if np.array_equal(frame, np.eye(4)):
        return lines
    inv = np.linalg.inv(frame)
    return [line @ inv[:3, :3].T + inv[:3, 3] for line in lines]


def layer_lines(extractor, lines, camera, blocker, with_depth: bool = False) -> list[tuple[np.ndarray, bool]]:
    """What ``camera`` sees of the intersection ``lines`` as pixel polylines, hidden by the
    guidance (``extractor``'s own BVH) and by ``blocker`` (both in the layer's space) and
    joined and dropped by the contour ``extractor``'s rules (``with_depth``: each point's
    depth third, for Grease Pencil)."""
    if not lines:
        return []
    from ..core.visibility.intersections import visible_lines

    return visible_lines(lines, camera, (extractor.caster, blocker), extractor.margin,
                         join_px=extractor.join_px, min_length_px=extractor.min_length_px, with_depth=with_depth)
