#version 430
// Reflected radiance (W m^-2 sr^-1), shaded per vertex (camera.vert) and interpolated.
//#include "hole.glsl"
in vec3 v_rel;                   // position minus u_shift
in float v_radiance;
layout(location = 0) out float f_radiance;
uniform vec3 u_shift;

void main() {
#if USE_HOLE
    if (in_hole(v_rel + u_shift)) discard;
#endif
    f_radiance = v_radiance;
}
