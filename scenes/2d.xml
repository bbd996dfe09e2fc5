<!--
  The 2D setup of APAP: a planar mesh in z = 0 (normalised to the unit square) seen by one pinhole at
  (0, 0, 1) with a horizontal field of view of 53.14 degrees, so the unit square fills the frame.
  Unlit look: the mesh emits its texture (no shading), over a constant background colour.

  Copy this file for a new mesh, or load it with apap_mi.render.load_scene("2d", mesh=...), which
  fills in $mesh and $texture. Output is linear radiance (the sRGB texture, linearised).
-->
<scene version="3.0.0">
    <default name="mesh" value="mesh.obj"/>
    <default name="texture" value="mesh_texture.png"/>
    <default name="spp" value="64"/>
    <default name="width" value="512"/>
    <default name="height" value="512"/>
    <default name="fov" value="53.14"/>
    <default name="background" value="1, 1, 1"/>

    <!-- emission at the first hit only -->
    <integrator type="path">
        <integer name="max_depth" value="1"/>
    </integrator>

    <sensor type="perspective" id="front">
        <float name="fov" value="$fov"/>
        <string name="fov_axis" value="x"/>
        <transform name="to_world">
            <lookat origin="0, 0, 1" target="0, 0, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$width"/>
            <integer name="height" value="$height"/>
            <string name="pixel_format" value="rgb"/>
            <rfilter type="gaussian"/>
        </film>
    </sensor>

    <shape type="obj" id="mesh">
        <string name="filename" value="$mesh"/>
        <emitter type="area">
            <texture type="bitmap" name="radiance">
                <string name="filename" value="$texture"/>
                <string name="wrap_mode" value="clamp"/>
            </texture>
        </emitter>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0, 0, 0"/>
        </bsdf>
    </shape>

    <emitter type="constant" id="background">
        <rgb name="radiance" value="$background"/>
    </emitter>
</scene>
