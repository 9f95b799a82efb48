"""Run inside a fresh bpy process: register the add-on, draw every panel, run every operator on a sample.

Used by tests/test_addon_ui.py (dev registration) and by the packaged-zip test
(``--installed``: the extension installed from its zip, where only what a stock
Blender has can be imported besides the bundled wheels).  Prints one RESULT line.
"""
from __future__ import annotations

import importlib.abc
import importlib.machinery
import json
import os
import sys
import sysconfig
import traceback


class StockBlenderOnly(importlib.abc.MetaPathFinder):
    """Refuse imports a stock Blender could not satisfy: only the standard library, Blender's own modules
    (under the bpy package), numpy (Blender bundles it) and the folders in ``allow`` (the extension's wheels)."""

    STOCK = {"numpy", "bpy", "_bpy", "mathutils", "bmesh", "aud", "gpu", "idprop", "imbuf", "bl_math",
             "freestyle", "requests", "urllib3", "certifi", "idna", "charset_normalizer", "zstandard"}

    def __init__(self, allow, allow_dev=False):
        self.allow_dev = allow_dev
        import bpy as _bpy_probe   # noqa: F401  (imported before the blocker: it is stock)
        bpy_dir = _bpy_probe.__file__.split(os.sep + "bpy" + os.sep, 1)[0] + os.sep + "bpy"   # site-packages/bpy
        base = {"base": sys.base_prefix, "platbase": sys.base_prefix, "installed_base": sys.base_prefix}
        stdlib = [sysconfig.get_paths(vars=base)[k] for k in ("stdlib", "platstdlib")]   # not the venv's
        self.dirs = [os.path.realpath(d) for d in (*stdlib, bpy_dir, *allow)]
        self.blocked = set()

    def find_spec(self, name, path=None, target=None):
        top = name.partition(".")[0]
        if path is not None or top in self.STOCK or top in sys.builtin_module_names or top == "bl_ext":
            return None
        if top == "quake_addon" and not self.allow_dev:   # the development copy: use the installed one
            return self._refuse(name)
        # look only where a stock Blender looks: its own folders and the extension's wheels
        allowed = [p for p in sys.path if any(os.path.realpath(p or ".") == d or
                                              os.path.realpath(p or ".").startswith(d + os.sep) for d in self.dirs)]
        spec = importlib.machinery.PathFinder.find_spec(name, allowed)
        if spec is not None:
            return spec
        if importlib.machinery.PathFinder.find_spec(name) is None:
            return None                   # not installed anywhere: the normal ImportError
        return self._refuse(name)

    def _refuse(self, name):
        self.blocked.add(name.partition(".")[0])
        raise ModuleNotFoundError(f"No module named {name!r} (not in a stock Blender)", name=name)


BLOCKER = None
if "--" in sys.argv and json.loads(sys.argv[sys.argv.index("--") + 1]).get("stock_only"):
    _cfg = json.loads(sys.argv[sys.argv.index("--") + 1])
    BLOCKER = StockBlenderOnly(_cfg.get("allow", []), allow_dev=not _cfg.get("installed"))
    sys.meta_path.insert(0, BLOCKER)

import bpy  # noqa: E402


class FakeLayout:
    """Stands in for UILayout: records what a panel draws and checks that every property it names exists."""

    def __init__(self, log):
        self.log = log

    def _child(self, *a, **k):
        return FakeLayout(self.log)

    row = column = box = split = column_flow = grid_flow = _child

    def prop(self, data, name, **kw):
        if name not in data.bl_rna.properties:
            raise AttributeError(f"{data!r} has no property {name!r}")
        self.log.append(("prop", name))

    def operator(self, idname, **kw):
        mod, _, name = idname.partition(".")
        if not hasattr(getattr(bpy.ops, mod), name):
            raise AttributeError(f"no operator {idname}")
        self.log.append(("operator", idname))
        rna = getattr(getattr(bpy.ops, mod), name).get_rna_type()

        class Props:
            """The button's operator properties: setting one it does not have (or a bad enum value) fails."""

            def __setattr__(self, key, value):
                prop = rna.properties.get(key)
                if prop is None:
                    raise AttributeError(f"{idname} has no property {key!r}")
                if prop.type == "ENUM" and value not in prop.enum_items.keys():
                    raise ValueError(f"{idname}.{key}: {value!r} is not one of {list(prop.enum_items.keys())}")
        return Props()

    def label(self, **kw):
        self.log.append(("label", kw.get("text", "")))

    def separator(self, **kw):
        pass

    def template_list(self, listtype, *a, **kw):
        if not hasattr(bpy.types, listtype):
            raise AttributeError(f"no UIList {listtype}")
        self.log.append(("list", listtype))

    def template_icon(self, **kw):
        self.log.append(("icon", kw.get("icon_value")))


def draw_panels(panels) -> dict:
    out = {}
    for cls in panels:
        log = []
        fake = type("P", (), {"layout": FakeLayout(log)})()
        cls.draw(fake, bpy.context)
        out[cls.__name__] = len(log)
    return out


def call(op, **kw):
    try:
        return list(op("EXEC_DEFAULT", **kw))
    except RuntimeError as exc:        # an ERROR report, as Blender raises it to Python callers
        return str(exc)


def main(cfg: dict) -> dict:
    res = {}
    if cfg.get("installed"):
        bpy.ops.extensions.package_install_files(repo="user_default", filepath=cfg["zip"], enable_on_install=True)
        name = next(m for m in bpy.context.preferences.addons.keys() if m.endswith("quake_addon"))
        addon = sys.modules[name]
        res["module"] = name
    else:
        import quake_addon as addon
        addon.register()
        name = "quake_addon"
    panels_mod = sys.modules[f"{name}.operators.panels"]
    res["draw_empty"] = draw_panels(panels_mod.PANELS)
    s = bpy.context.scene.quake
    s.record_path = cfg["record"]
    res["intensity"] = call(bpy.ops.quake.record_intensity)
    res["last_class"] = s.last_class
    s.target_class, s.motion_path, s.duration_s = "6-", cfg["motion"], 5.0
    res["motion"] = call(bpy.ops.quake.make_motion)
    s.scene_path = cfg["scene"]
    res["import"] = call(bpy.ops.quake.import_scene_model, filepath=cfg["scene"] + "/scene.json")
    res["load"] = call(bpy.ops.quake.load_scene_model)
    res["export_model_glb"] = call(bpy.ops.quake.export_gltf, filepath=cfg["motion"] + ".glb")
    res["objects"] = sorted(o["quake_id"] for o in bpy.data.objects if o.get("quake_role") == "object")

    def select(*ids):
        bpy.ops.object.select_all(action="DESELECT")
        obs = [o for o in bpy.data.objects if o.get("quake_role") == "object" and o["quake_id"] in ids]
        for o in obs:
            o.select_set(True)
        bpy.context.view_layer.objects.active = obs[0] if obs else None
        return obs

    with bpy.context.temp_override(**_view3d_override()):
        res["poll_merge_one"] = bpy.ops.quake.merge_objects.poll() if select("low_box") else None
        select("low_box", "vase")
        res["merge"] = call(bpy.ops.quake.merge_objects)
        select("cabinet")
        res["split"] = call(bpy.ops.quake.split_object)
        select("ornament")
        res["fixed"] = call(bpy.ops.quake.mark_fixed, mode="FIXED")
        select("stack_2")
        res["ghost"] = call(bpy.ops.quake.delete_ghost)
        ob = select("stack_0")[0]
        ob.quake.friction = 0.64
        res["rb_friction"] = ob.rigid_body.friction
        ob.rigid_body.mass = 9.5
        res["write_back"] = call(bpy.ops.quake.write_back_scene_model)
        res["draw_loaded"] = draw_panels(panels_mod.PANELS)
    res["objects_after"] = sorted(o["quake_id"] for o in bpy.data.objects if o.get("quake_role") == "object")
    if cfg.get("build"):
        s.experience_path = cfg["experience"]
        s.duration_s = 3.0
        res["build"] = call(bpy.ops.quake.run_stage, stage="build")
        res["job_status"] = s.job_status
        sc = bpy.context.scene
        res["scene"] = sc.name
        res["impacts"] = len(sc.quake.impacts)
        res["sound_strips"] = sum(1 for st in sc.sequence_editor.strips_all if st.type == "SOUND") \
            if sc.sequence_editor else 0
        if len(sc.quake.impacts):
            res["jump"] = call(bpy.ops.quake.jump_to_impact, index=0)
            res["frame"] = sc.frame_current
            res["impact_frame"] = sc.quake.impacts[0].frame
        res["export"] = call(bpy.ops.quake.export_gltf, filepath=cfg["glb"])
        res["mixdown"] = call(bpy.ops.quake.mixdown, filepath=cfg["glb"] + ".wav")
        res["draw_experience"] = draw_panels(panels_mod.PANELS)
    # one-line errors
    s = bpy.context.scene.quake
    s.record_path = "/nonexistent/record.csv"
    res["bad_record"] = call(bpy.ops.quake.record_intensity)
    s.experience_path = ""
    res["no_folder"] = call(bpy.ops.quake.run_stage, stage="build")
    # unregister: nothing left behind
    if cfg.get("installed"):
        import addon_utils
        addon_utils.disable(name, default_set=True)
    else:
        addon.unregister()
    res["left_types"] = sorted(n for n in dir(bpy.types) if n.startswith("QUAKE_"))
    res["scene_prop_left"] = hasattr(bpy.types.Scene, "quake")
    res["object_prop_left"] = hasattr(bpy.types.Object, "quake")
    res["menu_left"] = any("quake" in getattr(f, "__module__", "") for f in
                           bpy.types.TOPBAR_MT_file_import.draw._draw_funcs + bpy.types.TOPBAR_MT_file_export.draw._draw_funcs) \
        if hasattr(bpy.types.TOPBAR_MT_file_import.draw, "_draw_funcs") else False
    return res


def _view3d_override() -> dict:
    return {}


if __name__ == "__main__":
    cfg = json.loads(sys.argv[sys.argv.index("--") + 1])
    try:
        result = main(cfg)
    except Exception:     # the test prints it
        result = {"crash": traceback.format_exc()}
    if BLOCKER is not None:
        result["blocked"] = sorted(BLOCKER.blocked)
    print("RESULT " + json.dumps(result))
