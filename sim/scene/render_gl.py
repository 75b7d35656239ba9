"""What :class:`sim.scene.render.Renderer` changes inside pyrender 0.1.45 (pinned: these
touch its internals, and tests/sim/scene/test_render.py checks that they are still there):
a fast fragment shader for the colour pass (Lambert + Blinn-Phong instead of PBR, for a
software renderer) served by a shader program cache, and the colour framebuffer's MSAA
sample count. pyrender is imported inside the functions, in the worker that renders."""
from __future__ import annotations

import hashlib
import tempfile
from functools import lru_cache
from pathlib import Path

from rede.core.atomic import atomic_write_text

_FAST_FRAG = """#version 330 core
// Lambert + normalised Blinn-Phong, pyrender's uniforms and light units; sRGB <-> linear with
// a gamma of 2 (squares and square roots: cheap on a software renderer).  The light loops run
// to compile-time counts N_*_LIGHTS (one program per light set-up): loops over uniform arrays
// with a run-time bound cost llvmpipe several times more.
struct SpotLight { vec3 color; float intensity; float range; vec3 position; vec3 direction;
                   float light_angle_scale; float light_angle_offset; };
struct DirectionalLight { vec3 color; float intensity; vec3 direction; };
struct PointLight { vec3 color; float intensity; float range; vec3 position; };
struct Material {
    vec3 emissive_factor;
#ifdef USE_METALLIC_MATERIAL
    vec4 base_color_factor;
    float metallic_factor;
    float roughness_factor;
#endif
#ifdef USE_GLOSSY_MATERIAL
    vec4 diffuse_factor;
    vec3 specular_factor;
    float glossiness_factor;
#endif
#ifdef HAS_BASE_COLOR_TEX
    sampler2D base_color_texture;
#endif
#ifdef HAS_DIFFUSE_TEX
    sampler2D diffuse_texture;
#endif
};
uniform Material material;
uniform PointLight point_lights[MAX_POINT_LIGHTS];
uniform int n_point_lights;
uniform DirectionalLight directional_lights[MAX_DIRECTIONAL_LIGHTS];
uniform int n_directional_lights;
uniform SpotLight spot_lights[MAX_SPOT_LIGHTS];
uniform int n_spot_lights;
uniform vec3 cam_pos;
uniform vec3 ambient_light;
in vec3 frag_position;
#ifdef NORMAL_LOC
in vec3 frag_normal;
#endif
#ifdef TEXCOORD_0_LOC
in vec2 uv_0;
#endif
#ifdef TEXCOORD_1_LOC
in vec2 uv_1;
#endif
#ifdef COLOR_0_LOC
in vec4 color_multiplier;
#endif
out vec4 frag_color;
const float PI = 3.141592653589793;

vec3 c_diff; vec3 f0; float shininess; float spec_norm;

vec3 shade(vec3 n, vec3 v, vec3 l, vec3 radiance) {
    float nl = max(dot(n, l), 0.0);
    float nh = max(dot(n, normalize(l + v)), 0.0);
    return radiance * nl * (c_diff + f0 * (spec_norm * pow(nh, shininess)));
}

void main() {
#ifdef USE_METALLIC_MATERIAL
    vec4 base = material.base_color_factor;
    float rough = clamp(material.roughness_factor, 0.04, 1.0);
    float metal = clamp(material.metallic_factor, 0.0, 1.0);
#ifdef HAS_BASE_COLOR_TEX
    base = base * texture(material.base_color_texture, uv_0);
#endif
#else
    vec4 base = vec4(1.0);
    float rough = 0.7;
    float metal = 0.0;
#ifdef USE_GLOSSY_MATERIAL
    base = material.diffuse_factor;
    rough = clamp(1.0 - material.glossiness_factor, 0.04, 1.0);
#ifdef HAS_DIFFUSE_TEX
    base = base * texture(material.diffuse_texture, uv_0);
#endif
#endif
#endif
#ifdef COLOR_0_LOC
    base = base * color_multiplier;
#endif
    vec3 albedo = base.rgb * base.rgb;
    c_diff = albedo * (0.96 * (1.0 - metal) / PI);
    f0 = mix(vec3(0.04), albedo, metal);
    float a2 = rough * rough * rough * rough;
    shininess = max(2.0 / max(a2, 1e-4) - 2.0, 1.0);
    spec_norm = (shininess + 8.0) / (8.0 * PI);
    vec3 v = normalize(cam_pos - frag_position);
#ifdef NORMAL_LOC
    vec3 n = normalize(frag_normal);
#else
    vec3 n = v;
#endif
    vec3 color = albedo * ambient_light;
    for (int i = 0; i < N_DIRECTIONAL_LIGHTS; i++) {
        color += shade(n, v, -directional_lights[i].direction,
                       directional_lights[i].intensity * directional_lights[i].color);
    }
    for (int i = 0; i < N_POINT_LIGHTS; i++) {
        vec3 d = point_lights[i].position - frag_position;
        float d2 = dot(d, d);
        color += shade(n, v, d * inversesqrt(d2),
                       point_lights[i].intensity / d2 * point_lights[i].color);
    }
    for (int i = 0; i < N_SPOT_LIGHTS; i++) {
        vec3 d = spot_lights[i].position - frag_position;
        float d2 = dot(d, d);
        vec3 l = d * inversesqrt(d2);
        float cd = clamp(dot(spot_lights[i].direction, -l), 0.0, 1.0);
        float att = clamp(cd * spot_lights[i].light_angle_scale
                          + spot_lights[i].light_angle_offset, 0.0, 1.0);
        color += shade(n, v, l, att * att * spot_lights[i].intensity / d2 * spot_lights[i].color);
    }
    color += material.emissive_factor * material.emissive_factor;
    frag_color = vec4(sqrt(clamp(color, 0.0, 1.0)), base.a);
}
"""


@lru_cache(maxsize=1)
def _fast_frag_path() -> str:
    """The fast fragment shader written once to the temp folder (atomically), by content hash."""
    digest = hashlib.sha1(_FAST_FRAG.encode()).hexdigest()[:12]
    path = Path(tempfile.gettempdir()) / f"rede_sim_fast_mesh_{digest}.frag"
    if not path.is_file() or path.read_text() != _FAST_FRAG:
        atomic_write_text(path, _FAST_FRAG)
    return str(path)


def fast_program_cache():
    """A pyrender ``ShaderProgramCache`` serving the fast shader for the colour pass, compiled
    for the light counts in its ``light_counts`` (directional, spot, point) attribute."""
    from pyrender.shader_program import ShaderProgramCache

    class FastShaderCache(ShaderProgramCache):
        light_counts = (0, 0, 0)

        def get_program(self, vertex_shader, fragment_shader, geometry_shader=None, defines=None):
            if fragment_shader == "mesh.frag":
                fragment_shader = _fast_frag_path()   # absolute: os.path.join keeps it
                nd, ns, np_ = self.light_counts
                defines = dict(defines or {}, N_DIRECTIONAL_LIGHTS=nd, N_SPOT_LIGHTS=ns,
                               N_POINT_LIGHTS=np_)
            return super().get_program(vertex_shader, fragment_shader, geometry_shader, defines)

    return FastShaderCache()


def set_msaa(renderer, samples: int) -> None:
    """Make one pyrender ``Renderer`` build its colour framebuffer with ``samples`` samples.

    pyrender 0.1.45 hard-codes 4 in ``_configure_main_framebuffer``; this wraps that method of
    this instance only, swapping the GL call it makes for the duration of the call.
    """
    if samples == 4:
        return
    import pyrender.renderer as pr_renderer

    configure = renderer._configure_main_framebuffer

    def configure_with_samples():
        storage = pr_renderer.glRenderbufferStorageMultisample
        pr_renderer.glRenderbufferStorageMultisample = (
            lambda target, _samples, fmt, w, h: storage(target, samples, fmt, w, h))
        try:
            configure()
        finally:
            pr_renderer.glRenderbufferStorageMultisample = storage

    renderer._configure_main_framebuffer = configure_with_samples
