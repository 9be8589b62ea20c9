#version 410 core
// Precise depth and the class id in one pass, into a two-channel float32 target (no conversion:
// the float32 eye-space depth is stored bit for bit). `color` is pyrender's segmentation colour,
// class id / 255, set per node; the CPU rounds it back to the id.
in float eye_depth;
uniform vec3 color;
out vec4 frag_color;

void main()
{
    frag_color = vec4(eye_depth, color.r, 0.0, 0.0);
}
