<!--
  The 3D setup of APAP: a mesh normalised to the unit cube seen by four pinholes at radius 1.5 looking
  at the origin, +y up, horizontal field of view 53.14 degrees: front (0, 0, 1.5), right (1.5, 0, 0),
  left (-1.5, 0, 0) and back (0, 0, -1.5), the order of the official code's camera list.
  Unlit look: the mesh emits its texture (no shading), over a constant background colour.

  Copy this file for a new mesh, or load it with apap_mi.render.load_scene("3d_four_view", mesh=...), which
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
            <lookat origin="0, 0, 1.5" target="0, 0, 0" up="0, 1, 0"/>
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

    <sensor type="perspective" id="right">
        <float name="fov" value="$fov"/>
        <string name="fov_axis" value="x"/>
        <transform name="to_world">
            <lookat origin="1.5, 0, 0" target="0, 0, 0" up="0, 1, 0"/>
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

    <sensor type="perspective" id="left">
        <float name="fov" value="$fov"/>
        <string name="fov_axis" value="x"/>
        <transform name="to_world">
            <lookat origin="-1.5, 0, 0" target="0, 0, 0" up="0, 1, 0"/>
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

    <sensor type="perspective" id="back">
        <float name="fov" value="$fov"/>
        <string name="fov_axis" value="x"/>
        <transform name="to_world">
            <lookat origin="0, 0, -1.5" target="0, 0, 0" up="0, 1, 0"/>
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
