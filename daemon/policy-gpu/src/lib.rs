//! The policy network's forward pass on wgpu compute shaders: the same network, weights and
//! batches as `matching_policy`'s CPU engine, run on any Vulkan adapter (a GPU, or Mesa's software
//! Vulkan, lavapipe, for testing). Its backward pass is not here yet: training runs on the CPU.
//!
//! ```no_run
//! # fn main() -> Result<(), matching_policy_gpu::GpuError> {
//! use matching_policy::network::{NetConfig, Network};
//! let network = Network::new(NetConfig::default(), 0).expect("config");
//! let gpu = matching_policy_gpu::GpuNetwork::new(&network)?;
//! println!("running on {}", gpu.adapter_name());
//! # Ok(())
//! # }
//! ```

use std::collections::HashMap;

use matching_policy::{
    PolicyError, SegmentForward,
    input::{Batch, Segment},
    network::{Network, OUTPUT_WIDTH},
};
use wgpu::util::DeviceExt;

/// Why the GPU path cannot run.
#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    /// No adapter (no GPU and no software Vulkan).
    #[error(
        "no wgpu adapter: no Vulkan GPU or driver found (for the software one: sudo apt-get install mesa-vulkan-drivers)"
    )]
    NoAdapter,
    /// The adapter refused a device.
    #[error("wgpu device: {0}")]
    Device(String),
    /// The network does not have a tensor the GPU path needs.
    #[error("the network has no tensor {0}")]
    MissingTensor(String),
    /// The work does not fit the adapter's limits.
    #[error("{0}")]
    TooLarge(String),
    /// Reading the result back failed.
    #[error("reading back from the GPU: {0}")]
    Readback(String),
    /// A segment was run before the segments it reads.
    #[error("{0}")]
    Order(String),
}

const NONE: u32 = u32::MAX;
const ACCUMULATE: u32 = 1;
/// Bytes between uniform slots (the usual minimum dynamic-offset alignment).
const SLOT_BYTES: u64 = 256;
/// Slots in the attention kernel's private score array.
const MAX_SLOTS: usize = 32;

/// One dispatch: a kernel, its 16 words of parameters and its workgroup counts.
#[derive(Debug, Clone, Copy)]
struct Dispatch {
    kernel: Kernel,
    words: [u32; 16],
    groups: [u32; 2],
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum Kernel {
    Matmul,
    LayerNorm,
    Gelu,
    Copy,
    Attention,
    MaxPool,
}

impl Kernel {
    const ALL: [Kernel; 6] = [
        Kernel::Matmul,
        Kernel::LayerNorm,
        Kernel::Gelu,
        Kernel::Copy,
        Kernel::Attention,
        Kernel::MaxPool,
    ];

    fn entry(self) -> &'static str {
        match self {
            Kernel::Matmul => "matmul",
            Kernel::LayerNorm => "layer_norm",
            Kernel::Gelu => "gelu",
            Kernel::Copy => "copy",
            Kernel::Attention => "attention",
            Kernel::MaxPool => "max_pool",
        }
    }
}

/// One segment's work: offsets (in f32 or u32 elements) into the arena, bump-allocated from
/// `base` (where the earlier segments' values end), and into its own index buffer.
#[derive(Debug, Default)]
struct Plan {
    base: usize,
    /// The initial values of `base..arena_len` (zeros past the last initialised allocation).
    arena: Vec<f32>,
    arena_len: usize,
    index: Vec<u32>,
    dispatches: Vec<Dispatch>,
}

impl Plan {
    /// A plan whose allocations start at arena element `base`.
    fn starting_at(base: usize) -> Self {
        Self {
            base,
            arena_len: base,
            ..Self::default()
        }
    }

    /// Room for `len` values, optionally initialised from `data`.
    fn alloc(&mut self, len: usize, data: Option<&[f32]>) -> u32 {
        let at = self.arena_len;
        self.arena_len += len.max(1);
        if let Some(d) = data {
            self.arena.resize(at - self.base, 0.0);
            self.arena.extend_from_slice(d);
        }
        at as u32
    }

    fn indices(&mut self, data: &[u32]) -> u32 {
        let at = self.index.len() as u32;
        self.index.extend_from_slice(data);
        self.index.push(NONE);
        at
    }

    fn push(&mut self, kernel: Kernel, words: &[u32], groups: [u32; 2]) {
        let mut w = [0u32; 16];
        w[..words.len()].copy_from_slice(words);
        self.dispatches.push(Dispatch {
            kernel,
            words: w,
            groups,
        });
    }

    fn linear_groups(n: usize) -> [u32; 2] {
        let groups = n.div_ceil(256).max(1);
        [groups.min(65535) as u32, groups.div_ceil(65535) as u32]
    }

    /// `c (+)= a[m, k] · params[b][k, n] (+ params[bias])`.
    #[allow(clippy::too_many_arguments)]
    fn matmul(
        &mut self,
        m: usize,
        k: usize,
        n: usize,
        a: u32,
        b: u32,
        c: u32,
        bias: Option<u32>,
        acc: bool,
    ) {
        if m == 0 || n == 0 {
            return;
        }
        let flags = if acc { ACCUMULATE } else { 0 };
        self.push(
            Kernel::Matmul,
            &[
                m as u32,
                k as u32,
                n as u32,
                a,
                b,
                c,
                bias.unwrap_or(NONE),
                flags,
            ],
            [n.div_ceil(16) as u32, m.div_ceil(16) as u32],
        );
    }

    fn layer_norm(&mut self, rows: usize, width: usize, x: u32, gamma: u32, beta: u32, y: u32) {
        self.push(
            Kernel::LayerNorm,
            &[rows as u32, width as u32, 0, x, gamma, y, beta, 0],
            [rows.div_ceil(64).max(1) as u32, 1],
        );
    }

    fn elementwise(&mut self, kernel: Kernel, n: usize, src: u32, dst: u32) {
        self.push(
            kernel,
            &[n as u32, 0, 0, src, 0, dst, 0, 0],
            Self::linear_groups(n),
        );
    }
}

/// The network's weights on a device, with one compute pipeline per op.
#[derive(Debug)]
pub struct GpuNetwork {
    network: Network,
    device: wgpu::Device,
    queue: wgpu::Queue,
    layout: wgpu::BindGroupLayout,
    pipelines: HashMap<Kernel, wgpu::ComputePipeline>,
    params: wgpu::Buffer,
    offsets: HashMap<String, u32>,
    adapter: String,
}

impl GpuNetwork {
    /// Uploads `network` to the first adapter wgpu finds (any backend; Vulkan in the software
    /// case).
    pub fn new(network: &Network) -> Result<Self, GpuError> {
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor {
            backends: wgpu::Backends::all(),
            ..wgpu::InstanceDescriptor::new_without_display_handle()
        });
        let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            ..Default::default()
        }))
        .map_err(|_| GpuError::NoAdapter)?;
        let info = adapter.get_info();
        let limits = adapter.limits();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("matching-policy"),
            required_limits: limits,
            ..Default::default()
        }))
        .map_err(|e| GpuError::Device(e.to_string()))?;
        let storage = |binding, read_only| wgpu::BindGroupLayoutEntry {
            binding,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Storage { read_only },
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        };
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("forward"),
            entries: &[
                storage(0, true),
                storage(1, false),
                storage(2, true),
                wgpu::BindGroupLayoutEntry {
                    binding: 3,
                    visibility: wgpu::ShaderStages::COMPUTE,
                    ty: wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Uniform,
                        has_dynamic_offset: true,
                        min_binding_size: wgpu::BufferSize::new(64),
                    },
                    count: None,
                },
            ],
        });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("forward"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("forward.wgsl"),
            source: wgpu::ShaderSource::Wgsl(include_str!("forward.wgsl").into()),
        });
        let pipelines = Kernel::ALL
            .iter()
            .map(|&k| {
                let p = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                    label: Some(k.entry()),
                    layout: Some(&pipeline_layout),
                    module: &module,
                    entry_point: Some(k.entry()),
                    compilation_options: Default::default(),
                    cache: None,
                });
                (k, p)
            })
            .collect();
        let values = &network.params.values;
        let params = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("params"),
            contents: bytemuck::cast_slice(values),
            usage: wgpu::BufferUsages::STORAGE,
        });
        let offsets = network
            .params
            .entries
            .iter()
            .map(|e| (e.name.clone(), e.range.start as u32))
            .collect();
        Ok(Self {
            network: network.clone(),
            device,
            queue,
            layout,
            pipelines,
            params,
            offsets,
            adapter: format!("{} ({:?}, {:?})", info.name, info.device_type, info.backend),
        })
    }

    /// The adapter's name, type and backend.
    pub fn adapter_name(&self) -> &str {
        &self.adapter
    }

    /// The network whose weights are on the device.
    pub fn network(&self) -> &Network {
        &self.network
    }

    fn param(&self, name: &str) -> Result<u32, GpuError> {
        self.offsets
            .get(name)
            .copied()
            .ok_or_else(|| GpuError::MissingTensor(name.to_owned()))
    }

    /// Plans `c (+)= a · {prefix}.weight + {prefix}.bias` over `rows` rows.
    #[allow(clippy::too_many_arguments)]
    fn linear(
        &self,
        plan: &mut Plan,
        rows: usize,
        k: usize,
        n: usize,
        a: u32,
        prefix: &str,
        c: u32,
        accumulate: bool,
    ) -> Result<(), GpuError> {
        let w = self.param(&format!("{prefix}.weight"))?;
        let b = self.param(&format!("{prefix}.bias"))?;
        plan.matmul(rows, k, n, a, w, c, Some(b), accumulate);
        Ok(())
    }

    /// Plans `LN(x)` with `{prefix}.gamma` and `{prefix}.beta`; returns where it lands.
    fn norm(
        &self,
        plan: &mut Plan,
        rows: usize,
        width: usize,
        x: u32,
        prefix: &str,
    ) -> Result<u32, GpuError> {
        let gamma = self.param(&format!("{prefix}.gamma"))?;
        let beta = self.param(&format!("{prefix}.beta"))?;
        let y = plan.alloc(rows * width, None);
        plan.layer_norm(rows, width, x, gamma, beta, y);
        Ok(y)
    }

    /// Runs every segment of `batch` (actions set) and returns the action gripper nodes'
    /// outputs, `[action rows, 7]`, as the CPU's `Network::forward` does.
    pub fn forward(&self, batch: &Batch) -> Result<Vec<f32>, GpuError> {
        let mut workspace = GpuWorkspace::default();
        for segment in Segment::ALL {
            self.forward_segment(&mut workspace, batch, segment)?;
        }
        Ok(workspace.output)
    }

    /// Runs one segment of `batch` on the values `workspace` holds of the segments before it, as
    /// the CPU's `Network::forward_segment` does: the demo segment first (it lays the workspace out
    /// for the batch's rows), then the current, then the action segment, each rerun as often as
    /// its input changes. Returns the action segment's outputs, `[action rows, 7]` (empty for the
    /// context segments).
    pub fn forward_segment<'w>(
        &self,
        workspace: &'w mut GpuWorkspace,
        batch: &Batch,
        segment: Segment,
    ) -> Result<&'w [f32], GpuError> {
        let c = self.network.config;
        let index = segment as usize;
        if segment == Segment::Demo {
            workspace.lay_out(c.blocks, batch.total_rows, c.width);
        } else if workspace.total_rows != batch.total_rows {
            return Err(GpuError::Order(format!(
                "the {segment:?} segment of a batch of {} rows needs that batch's demo segment \
                 first",
                batch.total_rows
            )));
        }
        let base = match index.checked_sub(1) {
            None => workspace.kv_end,
            Some(before) => workspace.ends[before].ok_or_else(|| {
                GpuError::Order(format!(
                    "the {segment:?} segment needs the {:?} segment first",
                    Segment::ALL[before]
                ))
            })?,
        };
        let mut plan = Plan::starting_at(base);
        let output = self.plan_segment(&mut plan, &workspace.kv, batch, segment)?;
        workspace.ends[index] = Some(plan.arena_len);
        for later in &mut workspace.ends[index + 1..] {
            *later = None;
        }
        workspace.output.clear();
        self.run(workspace, &plan, output)?;
        Ok(&workspace.output)
    }

    /// Plans `segment` of `batch` into `plan`, its keys and values into `kv`; returns where the
    /// action segment's outputs land and their length.
    fn plan_segment(
        &self,
        plan: &mut Plan,
        kv: &[[u32; 4]],
        batch: &Batch,
        segment: Segment,
    ) -> Result<Option<(u32, usize)>, GpuError> {
        let c = self.network.config;
        let (w, heads, f) = (c.width, c.heads, c.mlp_hidden);
        let bias_cols = c.blocks * heads;
        let ew = c.edge_feature_width();
        let seg = &batch.segments[segment as usize];
        let rows = seg.rows;
        let is_action = segment == Segment::Action;
        for edges in [&seg.spatial, &seg.identity] {
            if edges.slots > MAX_SLOTS {
                return Err(GpuError::TooLarge(format!(
                    "{} key slots per query; the GPU kernel takes up to {MAX_SLOTS}",
                    edges.slots
                )));
            }
        }
        // Local geometry: the PointNet over each node's group, max-pooled.
        let points = seg.group_offsets.last().copied().unwrap_or(0) as usize;
        let pw = c.point_feature_width();
        let (eh, eo) = (c.encoder.hidden, c.encoder.width);
        let pts = plan.alloc(points * pw, Some(&seg.point_features));
        let hidden = plan.alloc(points * eh, None);
        let act = plan.alloc(points * eh, None);
        let enc = plan.alloc(points * eo, None);
        self.linear(plan, points, pw, eh, pts, "encoder.in", hidden, false)?;
        plan.elementwise(Kernel::Gelu, points * eh, hidden, act);
        self.linear(plan, points, eh, eo, act, "encoder.out", enc, false)?;
        let groups = plan.indices(&seg.group_offsets);
        let geometry = plan.alloc(rows * eo, None);
        plan.push(
            Kernel::MaxPool,
            &[rows as u32, eo as u32, 0, enc, groups, geometry, 0, 0],
            [(rows * eo).div_ceil(64).max(1) as u32, 1],
        );
        // Edge biases of every block at once.
        let mut biases = [0u32; 2];
        for (slot, (feats, name)) in [
            (&seg.spatial_features, "edges.spatial.weight"),
            (&seg.identity_features, "edges.identity.weight"),
        ]
        .into_iter()
        .enumerate()
        {
            let edges = feats.len() / ew;
            let fa = plan.alloc(feats.len(), Some(feats));
            biases[slot] = plan.alloc(edges * bias_cols, None);
            let weight = self.param(name)?;
            plan.matmul(edges, ew, bias_cols, fa, weight, biases[slot], None, false);
        }
        let keys = [
            plan.indices(&seg.spatial.keys),
            plan.indices(&seg.identity.keys),
        ];
        // Token embedding.
        let fw = seg.features.len() / rows.max(1);
        let feats = plan.alloc(seg.features.len(), Some(&seg.features));
        let mut x = plan.alloc(rows * w, None);
        self.linear(plan, rows, fw, w, feats, "embed.features", x, false)?;
        let geometry_weight = self.param("embed.geometry.weight")?;
        plan.matmul(rows, eo, w, geometry, geometry_weight, x, None, true);
        let row0 = (seg.row_offset * w) as u32;
        for (l, block_kv) in kv.iter().enumerate() {
            let last = l + 1 == c.blocks;
            let mut residual = x;
            for (a, (kind, edges)) in [("spatial", &seg.spatial), ("identity", &seg.identity)]
                .into_iter()
                .enumerate()
            {
                // In the last block a context segment only leaves its identity keys.
                let queries = a == 0 || !last || is_action;
                let prefix = format!("blocks.{l}.{kind}");
                let normed = self.norm(plan, rows, w, residual, &format!("{prefix}.norm"))?;
                let (kb, vb) = (block_kv[2 * a], block_kv[2 * a + 1]);
                for (part, dst) in [("k", kb), ("v", vb)] {
                    let name = format!("{prefix}.{part}");
                    self.linear(plan, rows, w, w, normed, &name, dst + row0, false)?;
                }
                if !queries {
                    residual = NONE;
                    break;
                }
                let q = plan.alloc(rows * w, None);
                self.linear(plan, rows, w, w, normed, &format!("{prefix}.q"), q, false)?;
                let mixed = plan.alloc(rows * w, None);
                plan.push(
                    Kernel::Attention,
                    &[
                        rows as u32,
                        edges.slots as u32,
                        w as u32,
                        q,
                        kb,
                        vb,
                        0,
                        0,
                        heads as u32,
                        keys[a],
                        biases[a],
                        bias_cols as u32,
                        (l * heads) as u32,
                        mixed,
                    ],
                    [(rows * heads).div_ceil(64).max(1) as u32, 1],
                );
                residual =
                    self.residual(plan, rows, w, w, residual, mixed, &format!("{prefix}.o"))?;
            }
            if residual == NONE {
                break;
            }
            let prefix = format!("blocks.{l}.mlp");
            let normed = self.norm(plan, rows, w, residual, &format!("{prefix}.norm"))?;
            let hidden = plan.alloc(rows * f, None);
            let act = plan.alloc(rows * f, None);
            self.linear(
                plan,
                rows,
                w,
                f,
                normed,
                &format!("{prefix}.up"),
                hidden,
                false,
            )?;
            plan.elementwise(Kernel::Gelu, rows * f, hidden, act);
            x = self.residual(plan, rows, f, w, residual, act, &format!("{prefix}.down"))?;
        }
        if !is_action {
            return Ok(None);
        }
        let normed = self.norm(plan, rows, w, x, "head.norm")?;
        let out = plan.alloc(rows * OUTPUT_WIDTH, None);
        self.linear(plan, rows, w, OUTPUT_WIDTH, normed, "head.out", out, false)?;
        Ok(Some((out, rows * OUTPUT_WIDTH)))
    }

    /// Plans `out = residual + a · {prefix}.weight + {prefix}.bias` and returns `out`.
    #[allow(clippy::too_many_arguments)]
    fn residual(
        &self,
        plan: &mut Plan,
        rows: usize,
        k: usize,
        n: usize,
        residual: u32,
        a: u32,
        prefix: &str,
    ) -> Result<u32, GpuError> {
        let out = plan.alloc(rows * n, None);
        plan.elementwise(Kernel::Copy, rows * n, residual, out);
        self.linear(plan, rows, k, n, a, prefix, out, true)?;
        Ok(out)
    }

    /// Runs `plan` on `workspace`'s arena (grown when it is too small, keeping the earlier
    /// segments' values) and reads `output` back into `workspace.output`.
    fn run(
        &self,
        workspace: &mut GpuWorkspace,
        plan: &Plan,
        output: Option<(u32, usize)>,
    ) -> Result<(), GpuError> {
        let limit = self.device.limits().max_storage_buffer_binding_size as usize;
        let arena_bytes = plan.arena_len * 4;
        if arena_bytes > limit {
            return Err(GpuError::TooLarge(format!(
                "the batch needs {} MB of activations; the adapter binds at most {} MB",
                arena_bytes >> 20,
                limit >> 20
            )));
        }
        let arena = self.reserve(workspace, plan.arena_len, plan.base, limit / 4);
        let mut initial = plan.arena.clone();
        initial.resize(plan.arena_len - plan.base, 0.0);
        self.queue
            .write_buffer(arena, plan.base as u64 * 4, bytemuck::cast_slice(&initial));
        let index = self
            .device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("index"),
                contents: bytemuck::cast_slice(&plan.index),
                usage: wgpu::BufferUsages::STORAGE,
            });
        let mut uniforms = vec![0u8; plan.dispatches.len() * SLOT_BYTES as usize];
        for (i, d) in plan.dispatches.iter().enumerate() {
            let at = i * SLOT_BYTES as usize;
            uniforms[at..at + 64].copy_from_slice(bytemuck::cast_slice(&d.words));
        }
        let uniform = self
            .device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("ops"),
                contents: &uniforms,
                usage: wgpu::BufferUsages::UNIFORM,
            });
        let bind = self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("forward"),
            layout: &self.layout,
            entries: &[
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: self.params.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 1,
                    resource: arena.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 2,
                    resource: index.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 3,
                    resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                        buffer: &uniform,
                        offset: 0,
                        size: wgpu::BufferSize::new(64),
                    }),
                },
            ],
        });
        let mut encoder = self.device.create_command_encoder(&Default::default());
        {
            let mut pass = encoder.begin_compute_pass(&Default::default());
            for (i, d) in plan.dispatches.iter().enumerate() {
                pass.set_pipeline(&self.pipelines[&d.kernel]);
                pass.set_bind_group(0, &bind, &[(i as u64 * SLOT_BYTES) as u32]);
                pass.dispatch_workgroups(d.groups[0], d.groups[1], 1);
            }
        }
        let Some((output, output_len)) = output else {
            self.queue.submit([encoder.finish()]);
            return Ok(());
        };
        let bytes = (output_len * 4) as u64;
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: bytes.max(4),
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        encoder.copy_buffer_to_buffer(arena, output as u64 * 4, &staging, 0, bytes);
        self.queue.submit([encoder.finish()]);
        let slice = staging.slice(..);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.device
            .poll(wgpu::PollType::Wait {
                submission_index: None,
                timeout: None,
            })
            .map_err(|e| GpuError::Readback(e.to_string()))?;
        rx.recv()
            .map_err(|e| GpuError::Readback(e.to_string()))?
            .map_err(|e| GpuError::Readback(e.to_string()))?;
        let view = slice
            .get_mapped_range()
            .map_err(|e| GpuError::Readback(e.to_string()))?;
        workspace
            .output
            .extend_from_slice(bytemuck::cast_slice(&view[..output_len * 4]));
        Ok(())
    }

    /// `workspace`'s arena, made to hold `len` values (at most `max_len`): a new one, its first
    /// `keep` values copied from the old, when it is too small.
    fn reserve<'w>(
        &self,
        workspace: &'w mut GpuWorkspace,
        len: usize,
        keep: usize,
        max_len: usize,
    ) -> &'w wgpu::Buffer {
        let values = |buffer: &wgpu::Buffer| (buffer.size() / 4) as usize;
        let arena = match workspace.arena.take() {
            Some(arena) if values(&arena) >= len => arena,
            old => {
                let grown = old.as_ref().map_or(0, |o| values(o) * 3 / 2);
                let arena = self.device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("arena"),
                    size: len.max(grown).min(max_len) as u64 * 4,
                    usage: wgpu::BufferUsages::STORAGE
                        | wgpu::BufferUsages::COPY_SRC
                        | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                });
                if let Some(old) = &old
                    && keep > 0
                {
                    let mut encoder = self.device.create_command_encoder(&Default::default());
                    encoder.copy_buffer_to_buffer(old, 0, &arena, 0, keep as u64 * 4);
                    self.queue.submit([encoder.finish()]);
                }
                arena
            }
        };
        workspace.arena.insert(arena)
    }
}

/// The activations of one batch on the device, kept between calls as the CPU engine's
/// `Workspace` keeps them: every block's keys and values (over all the batch's rows), then each
/// segment's values after the segment before it, so that a chunk reruns only what changed (the
/// current segment once, the action segment at each denoising step) on the demo segment of its
/// episode.
#[derive(Debug, Default)]
pub struct GpuWorkspace {
    arena: Option<wgpu::Buffer>,
    /// The rows the keys and values are laid out for.
    total_rows: usize,
    /// Per block: spatial keys, spatial values, identity keys, identity values (arena offsets).
    kv: Vec<[u32; 4]>,
    /// Where the keys and values end.
    kv_end: usize,
    /// Where each segment's values end once it has run.
    ends: [Option<usize>; 3],
    /// The action segment's outputs of the last call.
    output: Vec<f32>,
}

impl GpuWorkspace {
    /// Lays out `blocks` blocks' keys and values over `rows` rows of `width`; forgets the
    /// segments run before.
    fn lay_out(&mut self, blocks: usize, rows: usize, width: usize) {
        let values = rows * width;
        self.total_rows = rows;
        self.kv = (0..blocks)
            .map(|l| std::array::from_fn(|j| ((4 * l + j) * values) as u32))
            .collect();
        self.kv_end = 4 * blocks * values;
        self.ends = [None; 3];
    }
}

/// The network on a device for [`matching_policy::DiffusionPolicy`]: its weights and its
/// workspace, so the demo segment's keys and values stay on the device across an episode's chunks
/// and each denoising step runs only the action segment there. (The rigid fit that turns a step's
/// outputs into x̂₀, and DDIM's update of the chunk's 8 × 7 numbers, stay on the CPU between
/// steps: a step reads back `[action rows, 7]` values.)
#[derive(Debug)]
pub struct GpuForward {
    network: GpuNetwork,
    workspace: GpuWorkspace,
}

impl GpuForward {
    /// `network` on the first adapter wgpu finds.
    pub fn new(network: &Network) -> Result<Self, GpuError> {
        Ok(Self {
            network: GpuNetwork::new(network)?,
            workspace: GpuWorkspace::default(),
        })
    }
}

impl SegmentForward for GpuForward {
    fn network(&self) -> &Network {
        self.network.network()
    }

    fn device(&self) -> String {
        self.network.adapter_name().to_owned()
    }

    fn forward_segment(&mut self, batch: &Batch, segment: Segment) -> Result<&[f32], PolicyError> {
        self.network
            .forward_segment(&mut self.workspace, batch, segment)
            .map_err(|e| PolicyError::Device(e.to_string()))
    }
}
