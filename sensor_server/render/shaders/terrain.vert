#version 430
// One terrain vertex from its index in the level grid (see terrain_gpu.py):
// bits [0,27) vertex index iy*n+ix, [27,30) log2(stride), bit 30 skirt.
uniform usampler2D u_layers;    // RGBA32UI atlas of packed layers (terrain_gpu.pack_layers)
uniform ivec2 u_atlas[8];       // texel offset of the stride-2^k grid in the atlas
uniform int u_n;                // vertices per side
uniform vec2 u_origin;          // scene (x, y) of vertex [0, 0]
uniform float u_spacing;        // m
uniform float u_skirt_drop_m;   // skirt drop per unit stride
uniform vec3 u_shift;           // render origin (the eye): coordinates are eye-relative for float precision
uniform mat4 u_vp;              // clip-from-(scene - shift)
uniform int u_caster_heights;   // 1 in the shadow pass: coarse strides take their windows' max height

out vec3 v_rel;                 // scene frame minus u_shift (eye-relative, precise), metres
out float v_albedo;
out float v_ice;                // ice fraction
out float v_aux;                // temperature_K (camera) or emitted band radiance (thermal)

void main() {
    int id = gl_VertexID & 0x07FFFFFF;
    int k = (gl_VertexID >> 27) & 7;
    int stride = 1 << k;
    bool skirt = ((gl_VertexID >> 30) & 1) != 0;
    ivec2 ij = ivec2(id % u_n, id / u_n);
    uvec4 L = texelFetch(u_layers, u_atlas[k] + ij / stride, 0);
    // The fragment shaders take face normals from derivatives, which saves interpolants.
    vec2 ai = unpackUnorm2x16(L.z);
    vec3 p = vec3(u_origin + vec2(ij) * u_spacing, uintBitsToFloat(u_caster_heights != 0 ? L.y : L.x));
    if (skirt) p.z -= u_skirt_drop_m * float(stride);
    v_rel = p - u_shift;
    v_albedo = 2.0 * ai.x;
    v_ice = ai.y;
    v_aux = uintBitsToFloat(L.w);
    gl_Position = u_vp * vec4(v_rel, 1.0);
}
