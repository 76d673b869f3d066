// Deterministic 3-D value noise with analytic gradient (quintic fade), hashed from
// integer lattice coordinates and a seed: no time, no state. After Inigo Quilez.
uint hash_u(uvec3 p, uint seed) {
    uint h = seed * 0x9E3779B9u;
    h ^= p.x * 0x85EBCA6Bu; h = (h ^ (h >> 15)) * 0x2C1B3C6Du;
    h ^= p.y * 0xC2B2AE35u; h = (h ^ (h >> 12)) * 0x297A2D39u;
    h ^= p.z * 0x27D4EB2Fu; h = (h ^ (h >> 15)) * 0x165667B1u;
    return h ^ (h >> 16);
}
float hash_f(ivec3 p, uint seed) {            // in [-1, 1]
    return float(hash_u(uvec3(p), seed) >> 8) * (2.0 / 16777215.0) - 1.0;
}
vec4 value_noise_d(vec3 x, uint seed) {        // (value, d/dx, d/dy, d/dz)
    vec3 fl = floor(x);
    ivec3 i = ivec3(fl);
    vec3 f = x - fl;
    vec3 u = f * f * f * (f * (f * 6.0 - 15.0) + 10.0);
    vec3 du = 30.0 * f * f * (f * (f - 2.0) + 1.0);
    float a = hash_f(i + ivec3(0, 0, 0), seed);
    float b = hash_f(i + ivec3(1, 0, 0), seed);
    float c = hash_f(i + ivec3(0, 1, 0), seed);
    float d = hash_f(i + ivec3(1, 1, 0), seed);
    float e = hash_f(i + ivec3(0, 0, 1), seed);
    float g = hash_f(i + ivec3(1, 0, 1), seed);
    float h = hash_f(i + ivec3(0, 1, 1), seed);
    float k = hash_f(i + ivec3(1, 1, 1), seed);
    float k1 = b - a, k2 = c - a, k3 = e - a;
    float k4 = a - b - c + d, k5 = a - c - e + h, k6 = a - b - e + g;
    float k7 = -a + b + c - d + e - g - h + k;
    float v = a + k1 * u.x + k2 * u.y + k3 * u.z + k4 * u.x * u.y + k5 * u.y * u.z + k6 * u.z * u.x
              + k7 * u.x * u.y * u.z;
    vec3 gr = du * vec3(k1 + k4 * u.y + k6 * u.z + k7 * u.y * u.z,
                        k2 + k5 * u.z + k4 * u.x + k7 * u.z * u.x,
                        k3 + k6 * u.x + k5 * u.y + k7 * u.x * u.y);
    return vec4(v, gr);
}
