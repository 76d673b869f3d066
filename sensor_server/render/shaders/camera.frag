#version 430
// Reflected radiance of the terrain (W m^-2 sr^-1), the formulas of radiometry.py.
//#include "hole.glsl"
//#include "noise.glsl"
in vec3 v_rel;                   // position minus u_shift
in float v_albedo;
in float v_ice;
layout(location = 0) out float f_radiance;

uniform vec3 u_shift;            // the eye (render origin), scene frame
uniform vec3 u_to_sun;           // unit, scene frame
uniform float u_E_sun;           // W m^-2 (0 when the sun is below the horizon)
uniform float u_E_fill;          // fill_light_fraction * solar irradiance, W m^-2 (also at night)
uniform float u_ll_weight;       // lunar-Lambert w
uniform float u_spec_k;          // ice lobe weight
uniform float u_spec_p;          // ice lobe exponent

uniform int u_use_shadow;
uniform sampler2DShadow u_shadow;
uniform mat4 u_light_vp;         // light clip-from-(scene - shift)
uniform vec2 u_shadow_texel;     // in shadow-map uv units
uniform float u_shadow_uv_scale; // part of the map in use this frame (viewport / map size)
uniform float u_shadow_texel_m;  // texel size on the ground, m
uniform float u_light_depth_m;   // depth range of the light box, m

uniform float u_lamp_I;          // W sr^-1 on the beam axis (0: no lamp)
uniform vec3 u_lamp_pos;         // scene frame
uniform vec3 u_lamp_dir;         // unit, beam axis
uniform float u_lamp_cos_half;   // cos of the beam half angle

uniform float u_detail;          // 0: no procedural detail, 1: on
uniform float u_detail_slope;    // bump slope contributed per octave
uniform float u_detail_albedo;   // relative albedo noise per octave
uniform float u_detail_wavelength_m;  // longest octave
uniform int u_detail_octaves;
uniform uint u_seed;

const float PI = 3.14159265358979;

float lunar_lambert(float mu0, float mu) {
    if (mu0 <= 0.0 || mu <= 0.0) return 0.0;
    return u_ll_weight * 2.0 * mu0 / (mu0 + mu) + (1.0 - u_ll_weight) * mu0;
}

float specular(vec3 n, vec3 s, vec3 v) {
    float mu0 = dot(n, s);
    if (mu0 <= 0.0 || dot(n, v) <= 0.0) return 0.0;
    vec3 h = normalize(s + v);
    return u_spec_k * (u_spec_p + 8.0) / (8.0 * PI) * pow(max(dot(n, h), 0.0), u_spec_p) * mu0;
}

const float NORMAL_OFFSET_TEXELS = 0.0;
const float DEPTH_BIAS_TEXELS = 1.0;
const float SLOPE_BIAS_TEXELS = 2.0;

float shadow_lit(vec3 n_geo) {
    if (u_use_shadow == 0) return 1.0;
    float c = clamp(dot(n_geo, u_to_sun), 0.0, 1.0);
    if (c <= 0.0) return 0.0;
    float tan_t = min(sqrt(max(1.0 - c * c, 0.0)) / max(c, 1e-3), 10.0);
    // Slope-scaled depth bias (metres along the light) keeps lit slopes free of acne. No normal
    // offset: under a 12 deg sun, raising the receiver by d shortens a shadow by d / tan(12 deg)
    // = 4.7 d, and a 1-texel offset put shadow edges metres toward the sun at 1200 m. A depth
    // bias only lightens the strip next to the caster, where the ray is shorter than the bias.
    vec3 p = v_rel + n_geo * (NORMAL_OFFSET_TEXELS * u_shadow_texel_m);
    vec4 lp = u_light_vp * vec4(p, 1.0);
    vec3 q = lp.xyz / lp.w * 0.5 + 0.5;
    if (q.x <= 0.0 || q.x >= 1.0 || q.y <= 0.0 || q.y >= 1.0) return 1.0;
    float bias = u_shadow_texel_m * (DEPTH_BIAS_TEXELS + SLOPE_BIAS_TEXELS * tan_t) / u_light_depth_m;
    q.xy *= u_shadow_uv_scale;
    // 4 bilinear-compared taps half a texel off centre: a 3 x 3 texel PCF footprint.
    float s = 0.0;
    for (int j = 0; j < 2; ++j)
        for (int i = 0; i < 2; ++i)
            s += texture(u_shadow, vec3(q.xy + (vec2(i, j) - 0.5) * u_shadow_texel, q.z - bias));
    return s * 0.25;
}

vec3 v_world;                    // scene frame (absolute: the procedural detail is tied to the ground)

void main() {
    v_world = v_rel + u_shift;
#if USE_HOLE
    if (in_hole(v_world)) discard;
#endif
    // Face normal from screen derivatives (triangles span ~2 px, so facets do not show), turned
    // toward the viewer; it saves three interpolants per triangle, which llvmpipe sets up on one thread.
    vec3 n_geo = normalize(cross(dFdx(v_rel), dFdy(v_rel)));
    if (dot(n_geo, v_rel) > 0.0) n_geo = -n_geo;
    vec3 n = n_geo;
    float albedo = v_albedo;
    float ice = clamp(v_ice, 0.0, 1.0);
    if (u_detail > 0.0) {
        // Sub-metre bump and albedo noise in world coordinates, each octave faded out
        // between 4 and 2 pixels of footprint so it never aliases at altitude.
        float fw = max(length(dFdx(v_rel)), length(dFdy(v_rel)));
        float lam = u_detail_wavelength_m;
        mat3 R = mat3(0.00, 0.80, 0.60, -0.80, 0.36, -0.48, -0.60, -0.48, 0.64);
        mat3 M = mat3(1.0);
        vec3 grad = vec3(0.0);
        float an = 0.0;
        for (int k = 0; k < u_detail_octaves; ++k) {
            float fade = clamp(lam / fw * 0.5 - 1.0, 0.0, 1.0);
            if (fade <= 0.0) break;
            vec4 nd = value_noise_d(M * v_world / lam, u_seed + uint(k));
            grad += fade * u_detail_slope * (transpose(M) * nd.yzw);
            an += fade * nd.x;
            lam *= 0.5;
            M = R * M;
        }
        grad *= (1.0 - 0.6 * ice);
        vec3 gt = grad - n_geo * dot(n_geo, grad);
        n = normalize(n_geo - gt);
        albedo *= max(1.0 + u_detail_albedo * an, 0.0);
    }
    vec3 v = normalize(-v_rel);
    float L = 0.0;
    if (u_E_sun > 0.0) {
        float lit = shadow_lit(n_geo);
        if (lit > 0.0) {
            float mu0 = dot(n, u_to_sun), mu = dot(n, v);
            L += u_E_sun * lit * (albedo / PI * lunar_lambert(mu0, mu) + ice * specular(n, u_to_sun, v));
        }
    }
    L += u_E_fill * albedo / PI * 0.5 * (1.0 + n.z);
    if (u_lamp_I > 0.0) {
        vec3 d = u_lamp_pos - v_world;
        float r2 = dot(d, d);
        vec3 s = d * inversesqrt(r2);
        float c_beam = dot(-s, u_lamp_dir);
        float beam = smoothstep(u_lamp_cos_half - 0.02, u_lamp_cos_half + 0.02, c_beam);
        if (beam > 0.0) {
            float E = u_lamp_I * beam / r2;
            L += E * (albedo / PI * lunar_lambert(dot(n, s), dot(n, v)) + ice * specular(n, s, v));
        }
    }
    f_radiance = L;
}
