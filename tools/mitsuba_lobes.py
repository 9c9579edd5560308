#!/usr/bin/env python3
"""Reference values of Mitsuba 3's microfacet BSDFs for btfrig's microfacet lobes.

Writes `tests/data/mitsuba-lobes.json`: for the Beckmann and GGX distributions at three
roughnesses, `f cos(theta_o)` of Mitsuba's `roughconductor` at deterministic light and view
directions about the normal `(0, 0, 1)`, once without Fresnel (`material = "none"`) and once with
a dielectric's exact Fresnel (`eta = 1.5`, `k = 0`). `src/model/lobe.rs`'s tests compare the
lobe with them (no Mitsuba needed at test time).

    python3 -m pip install mitsuba
    python3 tools/mitsuba_lobes.py            # rewrites tests/data/mitsuba-lobes.json

The output is bit-identical between runs (fixed directions, no sampling).
"""

import json
import math
import sys
from pathlib import Path

import mitsuba as mi

mi.set_variant("scalar_rgb")


def direction(theta_deg, phi_deg):
    t, p = math.radians(theta_deg), math.radians(phi_deg)
    return [math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t)]


def main():
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "tests/data/mitsuba-lobes.json")
    ctx = mi.BSDFContext()
    cases = []
    for distribution in ("beckmann", "ggx"):
        for alpha in (0.1, 0.2, 0.35):
            for fresnel in ("none", "dielectric"):
                spec = {
                    "type": "roughconductor",
                    "distribution": distribution,
                    "alpha": alpha,
                    "sample_visible": False,
                }
                if fresnel == "none":
                    spec["material"] = "none"
                else:
                    spec["eta"] = 1.5
                    spec["k"] = 0.0
                bsdf = mi.load_dict(spec)
                samples = []
                # The view (camera) at several elevations, the light around the mirror direction
                # and far from it, including grazing ones.
                for view_theta in (5.0, 30.0, 55.0, 75.0):
                    for light_theta in (2.0, 20.0, 40.0, 60.0, 80.0):
                        for light_phi in (180.0, 150.0, 100.0, 20.0):
                            wi = direction(view_theta, 0.0)
                            wo = direction(light_theta, light_phi)
                            si = mi.SurfaceInteraction3f()
                            si.sh_frame = mi.Frame3f(mi.Vector3f(0, 0, 1))
                            si.n = mi.Vector3f(0, 0, 1)
                            si.wi = mi.Vector3f(*wi)
                            si.uv = mi.Point2f(0.5, 0.5)
                            v = bsdf.eval(ctx, si, mi.Vector3f(*wo))
                            samples.append(
                                {"view": wi, "light": wo, "f_cos": float(v[0])}
                            )
                cases.append(
                    {
                        "distribution": distribution,
                        "alpha": alpha,
                        "fresnel": fresnel,
                        "samples": samples,
                    }
                )
    doc = {
        "generator": "tools/mitsuba_lobes.py",
        "mitsuba": mi.__version__,
        "bsdf": "roughconductor, normal (0, 0, 1), f cos(theta_o) of the red channel",
        "cases": cases,
    }
    out.write_text(json.dumps(doc, separators=(",", ":")) + "\n")
    print(f"wrote {out}: {sum(len(c['samples']) for c in cases)} samples")


if __name__ == "__main__":
    main()
