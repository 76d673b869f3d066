#version 430
// One terrain vertex (index layout as terrain.vert) and its reflected radiance (W m^-2 sr^-1),
// the formulas of radiometry.py, from the sun shading baked per vertex (render/bake.py): the
// fragments only interpolate it. Triangles span 2-4 output pixels (level of detail), and each
// coarse vertex carries the box average of the finer ones, so per-vertex shading keeps the
// radiance a pixel sees.
uniform usampler2D u_layers;     // RGBA32UI atlas (terrain_gpu.pack_layers, eight channels)
uniform ivec2 u_atlas[8];
uniform int u_n;
uniform vec2 u_origin;
uniform float u_spacing;
uniform float u_skirt_drop_m;
uniform vec3 u_shift;            // the eye (render origin), scene frame
uniform mat4 u_vp;               // clip-from-(scene - shift)

uniform vec3 u_to_sun;           // unit, scene frame
uniform float u_E_sun;           // W m^-2 (0 when the sun is below the horizon)
uniform float u_E_fill;          // fill_light_fraction * solar irradiance, W m^-2 (also at night)
uniform float u_ll_weight;       // lunar-Lambert w
uniform float u_spec_k;          // ice lobe weight
uniform float u_spec_p;          // ice lobe exponent
uniform float u_lamp_I;          // W sr^-1 on the beam axis (0: no lamp)
uniform vec3 u_lamp_rel;         // lamp position minus u_shift
uniform vec3 u_lamp_dir;         // unit, beam axis
uniform float u_lamp_cos_half;   // cos of the beam half angle

out vec3 v_rel;                  // scene frame minus u_shift, metres
out float v_radiance;
out float v_sun;                 // the sun's part of v_radiance (the detail program's bump scales it)
out float v_ice;

const float PI = 3.14159265358979;

float lunar_lambert(float mu0, float mu) {
    if (mu0 <= 0.0 || mu <= 0.0) return 0.0;
    return u_ll_weight * 2.0 * mu0 / (mu0 + mu) + (1.0 - u_ll_weight) * mu0;
}

float specular_lobe(vec3 n, vec3 s, vec3 v) {       // without the mu0 factor
    vec3 h = normalize(s + v);
    return u_spec_k * (u_spec_p + 8.0) / (8.0 * PI) * pow(max(dot(n, h), 0.0), u_spec_p);
}

void main() {
    int id = gl_VertexID & 0x07FFFFFF;
    int k = (gl_VertexID >> 27) & 7;
    int stride = 1 << k;
    bool skirt = ((gl_VertexID >> 30) & 1) != 0;
    ivec2 ij = ivec2(id % u_n, id / u_n);
    uvec4 L = texelFetch(u_layers, u_atlas[k] + ij / stride, 0);
    vec3 p = vec3(u_origin + vec2(ij) * u_spacing, uintBitsToFloat(L.x));
    if (skirt) p.z -= u_skirt_drop_m * float(stride);
    v_rel = p - u_shift;
    gl_Position = u_vp * vec4(v_rel, 1.0);

    vec2 ai = unpackUnorm2x16(L.z);
    float albedo = 2.0 * ai.x;
    float ice = ai.y;
    vec2 sun = unpackUnorm2x16(L.y);                 // lit * mu0, mu0 (detailed normal)
    vec2 nxy = unpackSnorm2x16(L.w);
    vec3 n = vec3(nxy, sqrt(max(1.0 - dot(nxy, nxy), 0.0)));
    vec3 v = normalize(-v_rel);
    float mu = dot(n, v);
    float Lr = 0.0;
    if (u_E_sun > 0.0 && sun.x > 0.0 && mu > 0.0) {
        float ll = u_ll_weight * 2.0 * sun.x / (sun.y + mu) + (1.0 - u_ll_weight) * sun.x;
        Lr += u_E_sun * (albedo / PI * ll + ice * specular_lobe(n, u_to_sun, v) * sun.x);
    }
    v_sun = Lr;
    v_ice = ice;
    Lr += u_E_fill * albedo / PI * 0.5 * (1.0 + n.z);
    if (u_lamp_I > 0.0) {
        vec3 d = u_lamp_rel - v_rel;
        float r2 = dot(d, d);
        vec3 s = d * inversesqrt(r2);
        float beam = smoothstep(u_lamp_cos_half - 0.02, u_lamp_cos_half + 0.02, dot(-s, u_lamp_dir));
        float mu0 = dot(n, s);
        if (beam > 0.0 && mu0 > 0.0 && mu > 0.0) {
            float E = u_lamp_I * beam / r2;
            Lr += E * (albedo / PI * lunar_lambert(mu0, mu) + ice * specular_lobe(n, s, v) * mu0);
        }
    }
    v_radiance = Lr;
}
