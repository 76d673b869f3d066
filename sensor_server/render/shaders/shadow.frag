#version 430
//#include "hole.glsl"
in vec3 v_rel;
uniform vec3 u_shift;
void main() {
#if USE_HOLE
    if (in_hole(v_rel + u_shift)) discard;
#endif
}
