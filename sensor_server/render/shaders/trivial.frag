#version 430
// The benchmark's baseline (bench/bench_render.py): the camera's mesh with the cheapest
// fragment there is, one interpolated value written out.
//#include "hole.glsl"
in vec3 v_rel;
layout(location = 0) out float f_radiance;
uniform vec3 u_shift;

void main() {
#if USE_HOLE
    if (in_hole(v_rel + u_shift)) discard;
#endif
    f_radiance = v_rel.z;
}
