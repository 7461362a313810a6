//! Draws a [`Scene`] with wgpu: each image a texture, every quad two
//! triangles, one pipeline (`texture × colour`: images get white, filled
//! quads a 1×1 white texture), nearest sampling, no blending. In the browser
//! [`SurfaceViewer`] draws into a canvas through WebGPU or WebGL2 (see
//! `web/viewer.js` for the fallback order); natively [`render_offscreen`]
//! draws into a texture and reads it back (tests and `egopm predict
//! --render gpu`).
//!
//! The target format is a plain `*8Unorm` one where the surface offers it,
//! so the bytes written are the scene's bytes; on an sRGB-only surface the
//! fragment shader undoes the encoding (off by at most one level).

use crate::error::{Error, Result};
use crate::render::scene::{Paint, Scene};

const SHADER: &str = r#"
struct VOut {
    @builtin(position) pos: vec4f,
    @location(0) uv: vec2f,
    @location(1) color: vec4f,
};

@vertex
fn vs(@location(0) pos: vec2f, @location(1) uv: vec2f, @location(2) color: vec4f) -> VOut {
    var o: VOut;
    o.pos = vec4f(pos, 0.0, 1.0);
    o.uv = uv;
    o.color = color;
    return o;
}

@group(0) @binding(0) var tex: texture_2d<f32>;
@group(0) @binding(1) var samp: sampler;

@fragment
fn fs(v: VOut) -> @location(0) vec4f {
    return textureSample(tex, samp, v.uv) * v.color;
}

fn to_linear(c: vec3f) -> vec3f {
    let lo = c / 12.92;
    let hi = pow((c + 0.055) / 1.055, vec3f(2.4));
    return select(hi, lo, c <= vec3f(0.04045));
}

@fragment
fn fs_srgb(v: VOut) -> @location(0) vec4f {
    let c = textureSample(tex, samp, v.uv) * v.color;
    return vec4f(to_linear(c.rgb), c.a);
}
"#;

#[repr(C)]
#[derive(Clone, Copy)]
struct Vertex {
    pos: [f32; 2],
    uv: [f32; 2],
    color: [u8; 4],
}

const VERTEX_BYTES: usize = std::mem::size_of::<Vertex>();

fn vertex_bytes(v: &[Vertex]) -> Vec<u8> {
    let mut out = Vec::with_capacity(v.len() * VERTEX_BYTES);
    for x in v {
        for f in x.pos.iter().chain(x.uv.iter()) {
            out.extend_from_slice(&f.to_le_bytes());
        }
        out.extend_from_slice(&x.color);
    }
    out
}

fn gpu_err(what: &str, e: impl std::fmt::Display) -> Error {
    Error::Invalid(format!("{what}: {e}"))
}

fn texture_group(
    device: &wgpu::Device,
    queue: &wgpu::Queue,
    layout: &wgpu::BindGroupLayout,
    sampler: &wgpu::Sampler,
    width: u32,
    height: u32,
    rgba: &[u8],
) -> wgpu::BindGroup {
    let size = wgpu::Extent3d { width, height, depth_or_array_layers: 1 };
    let tex = device.create_texture(&wgpu::TextureDescriptor {
        label: Some("egopm viewer image"),
        size,
        mip_level_count: 1,
        sample_count: 1,
        dimension: wgpu::TextureDimension::D2,
        format: wgpu::TextureFormat::Rgba8Unorm,
        usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
        view_formats: &[],
    });
    queue.write_texture(
        wgpu::TexelCopyTextureInfo { texture: &tex, mip_level: 0, origin: wgpu::Origin3d::ZERO, aspect: wgpu::TextureAspect::All },
        rgba,
        wgpu::TexelCopyBufferLayout { offset: 0, bytes_per_row: Some(4 * width), rows_per_image: Some(height) },
        size,
    );
    let view = tex.create_view(&wgpu::TextureViewDescriptor::default());
    device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: None,
        layout,
        entries: &[
            wgpu::BindGroupEntry { binding: 0, resource: wgpu::BindingResource::TextureView(&view) },
            wgpu::BindGroupEntry { binding: 1, resource: wgpu::BindingResource::Sampler(sampler) },
        ],
    })
}

/// The pipeline and the bits every frame shares, for one target format.
pub struct Renderer {
    device: wgpu::Device,
    queue: wgpu::Queue,
    pipeline: wgpu::RenderPipeline,
    layout: wgpu::BindGroupLayout,
    sampler: wgpu::Sampler,
    white: wgpu::BindGroup,
    format: wgpu::TextureFormat,
}

impl Renderer {
    pub fn new(device: wgpu::Device, queue: wgpu::Queue, format: wgpu::TextureFormat) -> Self {
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("egopm viewer"),
            source: wgpu::ShaderSource::Wgsl(SHADER.into()),
        });
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("egopm viewer texture"),
            entries: &[
                wgpu::BindGroupLayoutEntry {
                    binding: 0,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Texture {
                        sample_type: wgpu::TextureSampleType::Float { filterable: true },
                        view_dimension: wgpu::TextureViewDimension::D2,
                        multisampled: false,
                    },
                    count: None,
                },
                wgpu::BindGroupLayoutEntry {
                    binding: 1,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Sampler(wgpu::SamplerBindingType::Filtering),
                    count: None,
                },
            ],
        });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("egopm viewer"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let attributes = wgpu::vertex_attr_array![0 => Float32x2, 1 => Float32x2, 2 => Unorm8x4];
        let pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("egopm viewer"),
            layout: Some(&pipeline_layout),
            vertex: wgpu::VertexState {
                module: &module,
                entry_point: Some("vs"),
                compilation_options: Default::default(),
                buffers: &[Some(wgpu::VertexBufferLayout {
                    array_stride: VERTEX_BYTES as u64,
                    step_mode: wgpu::VertexStepMode::Vertex,
                    attributes: &attributes,
                })],
            },
            primitive: wgpu::PrimitiveState::default(),
            depth_stencil: None,
            multisample: wgpu::MultisampleState::default(),
            fragment: Some(wgpu::FragmentState {
                module: &module,
                entry_point: Some(if format.is_srgb() { "fs_srgb" } else { "fs" }),
                compilation_options: Default::default(),
                targets: &[Some(wgpu::ColorTargetState {
                    format,
                    blend: None,
                    write_mask: wgpu::ColorWrites::ALL,
                })],
            }),
            multiview_mask: None,
            cache: None,
        });
        let sampler = device.create_sampler(&wgpu::SamplerDescriptor {
            label: Some("egopm viewer nearest"),
            mag_filter: wgpu::FilterMode::Nearest,
            min_filter: wgpu::FilterMode::Nearest,
            ..Default::default()
        });
        let white = texture_group(&device, &queue, &layout, &sampler, 1, 1, &[255; 4]);
        Self { device, queue, pipeline, layout, sampler, white, format }
    }

    /// The format this renderer draws into.
    pub fn format(&self) -> wgpu::TextureFormat {
        self.format
    }

    pub fn device(&self) -> &wgpu::Device {
        &self.device
    }

    /// Records and submits the draw of `scene` into `target` (a view of a
    /// texture of the scene's size in this renderer's format).
    pub fn draw(&self, scene: &Scene, target: &wgpu::TextureView) {
        let groups: Vec<wgpu::BindGroup> =
            scene.images
            .iter()
            .map(|im| texture_group(&self.device, &self.queue, &self.layout, &self.sampler, im.width, im.height, &im.rgba))
            .collect();
        let (w, h) = (scene.width as f32, scene.height as f32);
        let mut verts = Vec::with_capacity(scene.quads.len() * 6);
        // runs of consecutive quads that share a texture: (group, first vertex, end)
        let mut runs: Vec<(Option<usize>, u32, u32)> = Vec::new();
        for q in &scene.quads {
            let [x0, y0, x1, y1] = q.rect;
            let (nx0, nx1) = (x0 / w * 2.0 - 1.0, x1 / w * 2.0 - 1.0);
            let (ny0, ny1) = (1.0 - y0 / h * 2.0, 1.0 - y1 / h * 2.0);
            let (tex, color) = match q.paint {
                Paint::Color(c) => (None, c),
                Paint::Image(i) => (Some(i), [255; 4]),
            };
            let v = |x, y, u, t| Vertex { pos: [x, y], uv: [u, t], color };
            let start = verts.len() as u32;
            verts.extend([
                v(nx0, ny0, 0.0, 0.0),
                v(nx1, ny0, 1.0, 0.0),
                v(nx0, ny1, 0.0, 1.0),
                v(nx1, ny0, 1.0, 0.0),
                v(nx1, ny1, 1.0, 1.0),
                v(nx0, ny1, 0.0, 1.0),
            ]);
            match runs.last_mut() {
                Some(r) if r.0 == tex => r.2 = start + 6,
                _ => runs.push((tex, start, start + 6)),
            }
        }
        let c = scene.background.map(|v| v as f64 / 255.0);
        let clear = if self.format.is_srgb() {
            let lin = |v: f64| if v <= 0.04045 { v / 12.92 } else { ((v + 0.055) / 1.055).powf(2.4) };
            wgpu::Color { r: lin(c[0]), g: lin(c[1]), b: lin(c[2]), a: c[3] }
        } else {
            wgpu::Color { r: c[0], g: c[1], b: c[2], a: c[3] }
        };
        let mut enc = self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("egopm viewer") });
        // a plain buffer and write_buffer: some WebGPU implementations refuse
        // `mappedAtCreation` buffers (SwiftShader in headless Chromium)
        let bytes = vertex_bytes(&verts);
        let buffer = (!verts.is_empty()).then(|| {
            let b = self.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("egopm viewer quads"),
                size: bytes.len() as u64,
                usage: wgpu::BufferUsages::VERTEX | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            self.queue.write_buffer(&b, 0, &bytes);
            b
        });
        {
            let mut pass = enc.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("egopm viewer"),
                color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                    view: target,
                    depth_slice: None,
                    resolve_target: None,
                    ops: wgpu::Operations { load: wgpu::LoadOp::Clear(clear), store: wgpu::StoreOp::Store },
                })],
                depth_stencil_attachment: None,
                timestamp_writes: None,
                occlusion_query_set: None,
                multiview_mask: None,
            });
            if let Some(buf) = &buffer {
                pass.set_pipeline(&self.pipeline);
                pass.set_vertex_buffer(0, buf.slice(..));
                for (tex, a, b) in runs {
                    pass.set_bind_group(0, tex.map_or(&self.white, |i| &groups[i]), &[]);
                    pass.draw(a..b, 0..1);
                }
            }
        }
        self.queue.submit([enc.finish()]);
    }
}

impl Renderer {
    /// Draws `scene` into an offscreen RGBA8 texture and copies it into a
    /// mappable buffer. -> the buffer and its padded row length.
    fn draw_offscreen(&self, scene: &Scene) -> (wgpu::Buffer, u32) {
        let size = wgpu::Extent3d { width: scene.width, height: scene.height, depth_or_array_layers: 1 };
        let tex = self.device.create_texture(&wgpu::TextureDescriptor {
            label: Some("egopm viewer target"),
            size,
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: self.format,
            usage: wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC,
            view_formats: &[],
        });
        self.draw(scene, &tex.create_view(&wgpu::TextureViewDescriptor::default()));
        let row = (4 * scene.width).div_ceil(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT) * wgpu::COPY_BYTES_PER_ROW_ALIGNMENT;
        let buf = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("egopm viewer readback"),
            size: (row * scene.height) as u64,
            usage: wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ,
            mapped_at_creation: false,
        });
        let mut enc = self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
        enc.copy_texture_to_buffer(
            wgpu::TexelCopyTextureInfo { texture: &tex, mip_level: 0, origin: wgpu::Origin3d::ZERO, aspect: wgpu::TextureAspect::All },
            wgpu::TexelCopyBufferInfo {
                buffer: &buf,
                layout: wgpu::TexelCopyBufferLayout { offset: 0, bytes_per_row: Some(row), rows_per_image: Some(scene.height) },
            },
            size,
        );
        self.queue.submit([enc.finish()]);
        (buf, row)
    }
}

/// The mapped buffer's rows without their padding.
fn unpad(buf: &wgpu::Buffer, row: u32, scene: &Scene) -> Result<Vec<u8>> {
    let view = buf.slice(..).get_mapped_range().map_err(|e| gpu_err("reading the picture back", e))?;
    let mut out = Vec::with_capacity((4 * scene.width * scene.height) as usize);
    for y in 0..scene.height as usize {
        out.extend_from_slice(&view[y * row as usize..][..4 * scene.width as usize]);
    }
    Ok(out)
}

/// Draws `scene` natively into an offscreen texture and reads it back:
/// `width * height * 4` RGBA bytes, like [`Scene::rasterize`]. Uses any
/// adapter wgpu finds (Vulkan or GL; lavapipe/llvmpipe on a machine without
/// a GPU). Returns the adapter's name too.
#[cfg(not(target_arch = "wasm32"))]
pub fn render_offscreen(scene: &Scene) -> Result<(Vec<u8>, String)> {
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
    let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions::default())).map_err(|e| {
        gpu_err("no GPU adapter (install a Vulkan or GL driver, e.g. Debian's mesa-vulkan-drivers)", e)
    })?;
    let name = format!("{} ({:?})", adapter.get_info().name, adapter.get_info().backend);
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        label: Some("egopm viewer"),
        required_limits: wgpu::Limits::downlevel_webgl2_defaults().using_resolution(adapter.limits()),
        ..Default::default()
    }))
    .map_err(|e| gpu_err("the GPU device did not start", e))?;
    let r = Renderer::new(device, queue, wgpu::TextureFormat::Rgba8Unorm);
    let (buf, row) = r.draw_offscreen(scene);
    let (tx, rx) = std::sync::mpsc::channel();
    buf.slice(..).map_async(wgpu::MapMode::Read, move |res| {
        let _ = tx.send(res);
    });
    r.device.poll(wgpu::PollType::wait_indefinitely()).map_err(|e| gpu_err("waiting for the GPU", e))?;
    rx.recv()
        .map_err(|e| gpu_err("reading the picture back", e))?
        .map_err(|e| gpu_err("reading the picture back", e))?;
    Ok((unpad(&buf, row, scene)?, name))
}

/// Draws scenes into a browser canvas through WebGPU or WebGL2.
#[cfg(target_arch = "wasm32")]
pub struct SurfaceViewer {
    // kept alive with the surface: dropping the instance loses the WebGPU device
    _instance: wgpu::Instance,
    surface: wgpu::Surface<'static>,
    renderer: Renderer,
    config: wgpu::SurfaceConfiguration,
    backend: &'static str,
    /// Set by the device's lost callback: why the device was lost.
    lost: std::sync::Arc<std::sync::Mutex<Option<String>>>,
}

#[cfg(target_arch = "wasm32")]
impl SurfaceViewer {
    /// Starts `backend` ("webgpu" or "webgl2") on `canvas`. A canvas that
    /// failed one backend keeps that context type: try the next on a new
    /// canvas.
    pub async fn new(canvas: web_sys::HtmlCanvasElement, backend: &str) -> Result<Self> {
        let (backends, name) = match backend {
            "webgpu" => {
                if !wgpu::util::is_browser_webgpu_supported().await {
                    return Err(Error::Invalid("WebGPU is not available in this browser".into()));
                }
                (wgpu::Backends::BROWSER_WEBGPU, "webgpu")
            }
            "webgl2" => (wgpu::Backends::GL, "webgl2"),
            other => return Err(Error::Invalid(format!("unknown renderer {other:?}: use webgpu or webgl2"))),
        };
        let (w, h) = (canvas.width().max(1), canvas.height().max(1));
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor { backends, ..wgpu::InstanceDescriptor::new_without_display_handle() });
        let surface = instance
            .create_surface(wgpu::SurfaceTarget::Canvas(canvas))
            .map_err(|e| gpu_err(&format!("{name} did not start on the canvas"), e))?;
        let adapter = instance
            .request_adapter(&wgpu::RequestAdapterOptions { compatible_surface: Some(&surface), ..Default::default() })
            .await
            .map_err(|e| gpu_err(&format!("no {name} adapter"), e))?;
        let (device, queue) = adapter
            .request_device(&wgpu::DeviceDescriptor {
                label: Some("egopm viewer"),
                required_limits: wgpu::Limits::downlevel_webgl2_defaults().using_resolution(adapter.limits()),
                ..Default::default()
            })
            .await
            .map_err(|e| gpu_err(&format!("the {name} device did not start"), e))?;
        let caps = surface.get_capabilities(&adapter);
        let format = caps
            .formats
            .iter()
            .copied()
            .find(|f| !f.is_srgb())
            .or_else(|| caps.formats.first().copied())
            .ok_or_else(|| Error::Invalid(format!("the {name} canvas offers no format")))?;
        let config = wgpu::SurfaceConfiguration {
            usage: wgpu::TextureUsages::RENDER_ATTACHMENT,
            format,
            width: w,
            height: h,
            present_mode: wgpu::PresentMode::Fifo,
            desired_maximum_frame_latency: 2,
            alpha_mode: caps.alpha_modes.first().copied().unwrap_or(wgpu::CompositeAlphaMode::Auto),
            view_formats: vec![],
            color_space: Default::default(),
        };
        let lost: std::sync::Arc<std::sync::Mutex<Option<String>>> = Default::default();
        let slot = lost.clone();
        device.set_device_lost_callback(move |reason, msg| {
            if let Ok(mut s) = slot.lock() {
                *s = Some(format!("{reason:?}: {msg}"));
            }
        });
        surface.configure(&device, &config);
        Ok(Self { _instance: instance, surface, renderer: Renderer::new(device, queue, format), config, backend: name, lost })
    }

    pub fn backend(&self) -> &'static str {
        self.backend
    }

    /// Why the device was lost, once it was (a lost WebGPU device draws nothing and says nothing).
    pub fn lost(&self) -> Option<String> {
        self.lost.lock().ok().and_then(|s| s.clone())
    }

    /// Draws `scene` with this canvas's device into an offscreen RGBA8
    /// texture and reads it back (`width * height * 4` bytes): what the
    /// canvas shows, checkable where the canvas itself cannot be read
    /// (a WebGPU canvas in headless Chromium reads back empty).
    pub async fn read_back(&self, scene: &Scene) -> Result<Vec<u8>> {
        let scope = self.renderer.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let r = Renderer::new(self.renderer.device.clone(), self.renderer.queue.clone(), wgpu::TextureFormat::Rgba8Unorm);
        let (buf, row) = r.draw_offscreen(scene);
        if let Some(e) = scope.pop().await {
            return Err(gpu_err(&format!("{} refused the drawing", self.backend), e));
        }
        let slot: std::rc::Rc<std::cell::RefCell<Option<std::result::Result<(), String>>>> = Default::default();
        let promise = js_sys::Promise::new(&mut |resolve, _reject| {
            let slot = slot.clone();
            buf.slice(..).map_async(wgpu::MapMode::Read, move |res| {
                *slot.borrow_mut() = Some(res.map_err(|e| e.to_string()));
                let _ = resolve.call0(&wasm_bindgen::JsValue::NULL);
            });
        });
        // WebGL2 maps on poll; WebGPU resolves on its own
        let _ = r.device.poll(wgpu::PollType::Poll);
        wasm_bindgen_futures::JsFuture::from(promise).await.map_err(|e| gpu_err("reading the picture back", format!("{e:?}")))?;
        let res = slot.borrow_mut().take();
        res.unwrap_or_else(|| Err("the GPU did not answer".into())).map_err(|e| gpu_err("reading the picture back", e))?;
        unpad(&buf, row, scene)
    }

    /// Draws `scene`; the canvas must already be the scene's size.
    pub fn render(&mut self, scene: &Scene) -> Result<()> {
        if let Some(why) = self.lost() {
            return Err(Error::Invalid(format!("the {} device was lost ({why})", self.backend)));
        }
        if (self.config.width, self.config.height) != (scene.width, scene.height) {
            self.config.width = scene.width;
            self.config.height = scene.height;
            self.surface.configure(self.renderer.device(), &self.config);
        }
        let frame = match self.surface.get_current_texture() {
            wgpu::CurrentSurfaceTexture::Success(t) | wgpu::CurrentSurfaceTexture::Suboptimal(t) => t,
            other => {
                self.surface.configure(self.renderer.device(), &self.config);
                return Err(Error::Invalid(format!("the {} canvas gave no frame to draw ({other:?})", self.backend)));
            }
        };
        self.renderer.draw(scene, &frame.texture.create_view(&wgpu::TextureViewDescriptor::default()));
        self.renderer.queue.present(frame);
        Ok(())
    }
}
