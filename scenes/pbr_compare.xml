<!--
  Physically based comparison scene for pictures of a source mesh and its deformations (source / ARAP /
  APAP rendered with the same camera and light): path tracing, a rough plastic BSDF with the mesh's
  texture as diffuse albedo, a diffuse ground plane under the mesh, a large area light (key) and a dim
  uniform environment (fill).

  Copy this file for a new mesh, or load it with apap_mi.render.load_scene("pbr_compare", mesh=...),
  which fills in $mesh, $texture and $ground (the lowest y of the mesh, where the plane goes).
  Output is linear radiance. The camera looks at the origin from the front-right and above; the
  `apap-mi render ... --views N` turntable rotates it about the y axis.
-->
<scene version="3.0.0">
    <default name="mesh" value="mesh.obj"/>
    <default name="texture" value="mesh_texture.png"/>
    <default name="ground" value="-0.5"/>
    <default name="spp" value="256"/>
    <default name="width" value="512"/>
    <default name="height" value="512"/>
    <default name="fov" value="40"/>
    <default name="max_depth" value="6"/>
    <default name="roughness" value="0.35"/>
    <default name="light" value="12"/>
    <default name="environment" value="0.25"/>

    <integrator type="path">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <sensor type="perspective" id="camera">
        <float name="fov" value="$fov"/>
        <string name="fov_axis" value="x"/>
        <transform name="to_world">
            <lookat origin="0.9, 0.65, 1.75" target="0, 0, 0" up="0, 1, 0"/>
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
        <bsdf type="twosided">
            <bsdf type="roughplastic">
                <float name="alpha" value="$roughness"/>
                <texture type="bitmap" name="diffuse_reflectance">
                    <string name="filename" value="$texture"/>
                    <string name="wrap_mode" value="clamp"/>
                </texture>
            </bsdf>
        </bsdf>
    </shape>

    <!-- ground: a 10 x 10 square in the plane y = $ground, facing up -->
    <shape type="rectangle" id="ground">
        <transform name="to_world">
            <scale value="5"/>
            <rotate x="1" angle="-90"/>
            <translate y="$ground"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.55, 0.55, 0.55"/>
        </bsdf>
    </shape>

    <!-- key light: a 1 x 1 area light above, in front and to the left, facing the origin -->
    <shape type="rectangle" id="key">
        <transform name="to_world">
            <scale value="0.5"/>
            <lookat origin="-1.2, 2.2, 1.6" target="0, 0, 0" up="0, 1, 0"/>
        </transform>
        <emitter type="area">
            <rgb name="radiance" value="$light"/>
        </emitter>
    </shape>

    <emitter type="constant" id="environment">
        <rgb name="radiance" value="$environment"/>
    </emitter>
</scene>
