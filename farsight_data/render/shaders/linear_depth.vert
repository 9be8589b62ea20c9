#version 410 core
// FarSight precise depth: the rasterised position is computed exactly as in pyrender's mesh.vert
// (same expression, same float32 uniforms), so this pass covers the same pixels as the RGB and label
// passes; the eye-space z is computed in double precision from a model-to-camera matrix that the
// renderer composes in float64 (sent as hi + lo float32 halves), so large world coordinates do not
// cancel in float32.
layout(location = 0) in vec3 position;
layout(location = INST_M_LOC) in mat4 inst_m;

uniform mat4 P;
uniform mat4 V;
uniform mat4 M;
uniform mat4 model_to_camera_hi;
uniform mat4 model_to_camera_lo;

out float eye_depth;

void main()
{
    gl_Position = P * V * M * inst_m * vec4(position, 1);
    dmat4 model_to_camera = dmat4(model_to_camera_hi) + dmat4(model_to_camera_lo);
    dvec4 eye = model_to_camera * dmat4(inst_m) * dvec4(position, 1.0);
    // OpenGL cameras look down -z: the z-depth along the optical axis is -eye.z. It is affine over
    // a planar triangle, so perspective-correct interpolation reproduces it exactly.
    eye_depth = float(-eye.z);
}
