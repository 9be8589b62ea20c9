#version 410 core
// Writes the float32 bits of the eye-space depth into the four 8-bit channels of the colour target
// (little-endian). k / 255 converts back to exactly k in a UNORM8 target, and blending is off, so the
// bits survive unchanged; the CPU reinterprets them as float32.
in float eye_depth;
out vec4 frag_color;

void main()
{
    uint b = floatBitsToUint(eye_depth);
    frag_color = vec4(float(b & 0xFFu), float((b >> 8) & 0xFFu), float((b >> 16) & 0xFFu), float(b >> 24)) / 255.0;
}
