"""Helpers the sim tests import by name (a conftest module name is not unique in a run)."""


def static(uid, x, y, phi=0.0, top="green", bottom="red", **kw):
    return {"id": uid, "top": top, "bottom": bottom,
            "trajectory": {"kind": "static", "pose": [x, y, phi]}, **kw}
