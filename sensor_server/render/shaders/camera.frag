#version 430
// Reflected radiance (W m^-2 sr^-1), shaded per vertex (camera.vert) and interpolated.
// USE_DETAIL (tiles whose grid is coarser than the pixels: the lowest few tens of metres):
// the sub-grid octaves of the bump and albedo noise the bake could not put on the vertices,
// per fragment, each faded out between 4 and 2 render pixels of footprint.
//#has USE_DETAIL
//#include "hole.glsl"
in vec3 v_rel;                   // position minus u_shift
in float v_radiance;
in float v_sun;
in float v_ice;
layout(location = 0) out float f_radiance;
uniform vec3 u_shift;

#if USE_DETAIL
//#include "noise.glsl"
uniform vec3 u_to_sun;
uniform float u_spacing;         // the level's grid spacing: octaves down to 2 cells are baked
uniform float u_detail;          // 0: no detail, 1: on
uniform float u_detail_slope;    // bump slope per octave
uniform float u_detail_albedo;   // relative albedo noise per octave
uniform float u_detail_wavelength_m;
uniform int u_detail_octaves;
uniform uint u_seed;

float detail_factor(out float sun_factor) {
    sun_factor = 1.0;
    if (u_detail <= 0.0) return 1.0;
    vec3 w = v_rel + u_shift;
    float fw = max(length(dFdx(v_rel)), length(dFdy(v_rel)));
    float lam = u_detail_wavelength_m;
    mat3 R = mat3(0.00, 0.80, 0.60, -0.80, 0.36, -0.48, -0.60, -0.48, 0.64);
    mat3 M = mat3(1.0);
    vec3 grad = vec3(0.0);
    float an = 0.0;
    for (int k = 0; k < u_detail_octaves; ++k) {
        float fade = clamp(lam / fw * 0.5 - 1.0, 0.0, 1.0);
        if (fade <= 0.0) break;
        // The complement of the bake's weight (render/bake.py: full at 2 cells, none at 1).
        float wk = fade * (1.0 - clamp(lam / u_spacing - 1.0, 0.0, 1.0));
        if (wk > 0.0) {
            vec4 nd = value_noise_d(M * w / lam, u_seed + 101u + uint(k));
            grad += wk * u_detail_slope * (transpose(M) * nd.yzw);
            an += wk * nd.x;
        }
        lam *= 0.5;
        M = R * M;
    }
    vec3 n = normalize(cross(dFdx(v_rel), dFdy(v_rel)));
    if (dot(n, v_rel) > 0.0) n = -n;
    grad *= (1.0 - 0.6 * clamp(v_ice, 0.0, 1.0));
    vec3 nb = normalize(n - (grad - n * dot(n, grad)));
    float mu0 = dot(n, u_to_sun);
    if (mu0 > 1e-3) sun_factor = clamp(max(dot(nb, u_to_sun), 0.0) / mu0, 0.0, 4.0);
    return max(1.0 + u_detail_albedo * an, 0.0);
}
#endif

void main() {
#if USE_HOLE
    if (in_hole(v_rel + u_shift)) discard;
#endif
#if USE_DETAIL
    float sun_factor;
    float a = detail_factor(sun_factor);
    f_radiance = (v_radiance + v_sun * (sun_factor - 1.0)) * a;
#else
    f_radiance = v_radiance;
#endif
}
