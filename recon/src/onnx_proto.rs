//! A minimal ONNX model writer (feature `onnx`): enough of the ONNX protobuf schema
//! (ModelProto, GraphProto, NodeProto, TensorProto, ValueInfoProto, AttributeProto) to build small
//! float graphs in code — the reference inpainting model the tests run through ONNX Runtime, and
//! baselines a user can export without Python.
//!
//! Field numbers follow onnx/onnx.proto (IR version 8). Only what the writer needs is encoded:
//! float tensors, int/ints/float attributes, fixed or named dimensions.

/// One tensor dimension of a graph input or output.
#[derive(Clone, Debug)]
pub enum Dim {
    Fixed(i64),
    /// A symbolic dimension (dynamic size), e.g. "height".
    Named(String),
}

/// A node attribute.
#[derive(Clone, Debug)]
pub enum Attr {
    Int(&'static str, i64),
    Ints(&'static str, Vec<i64>),
    Float(&'static str, f32),
}

#[derive(Clone, Debug)]
struct Node {
    op: String,
    inputs: Vec<String>,
    outputs: Vec<String>,
    attrs: Vec<Attr>,
}

#[derive(Clone, Debug)]
struct ValueInfo {
    name: String,
    dims: Vec<Dim>,
}

#[derive(Clone, Debug)]
struct Initializer {
    name: String,
    dims: Vec<i64>,
    data: Vec<f32>,
}

/// A float graph under construction. Node outputs name intermediate values; graph inputs and
/// outputs are float tensors.
#[derive(Clone, Debug, Default)]
pub struct Graph {
    name: String,
    nodes: Vec<Node>,
    inputs: Vec<ValueInfo>,
    outputs: Vec<ValueInfo>,
    initializers: Vec<Initializer>,
    counter: usize,
}

/// ONNX IR version written (ONNX 1.10+, read by ONNX Runtime >= 1.10).
const IR_VERSION: i64 = 8;
/// Default-domain opset: every operator the writer's users need exists unchanged in opset 13.
pub const OPSET: i64 = 13;
/// TensorProto.DataType.FLOAT.
const FLOAT: i64 = 1;

impl Graph {
    pub fn new(name: &str) -> Graph {
        Graph {
            name: name.to_string(),
            ..Graph::default()
        }
    }

    /// Declares a float graph input.
    pub fn input(&mut self, name: &str, dims: Vec<Dim>) -> String {
        self.inputs.push(ValueInfo {
            name: name.to_string(),
            dims,
        });
        name.to_string()
    }

    /// Declares a float graph output (a value some node produces).
    pub fn output(&mut self, name: &str, dims: Vec<Dim>) {
        self.outputs.push(ValueInfo {
            name: name.to_string(),
            dims,
        });
    }

    /// A constant float tensor (an initializer); returns its name.
    pub fn constant(&mut self, dims: &[i64], data: Vec<f32>) -> String {
        let name = format!("const{}", self.counter);
        self.counter += 1;
        self.initializers.push(Initializer {
            name: name.clone(),
            dims: dims.to_vec(),
            data,
        });
        name
    }

    /// Appends a node with one output and returns the output's (fresh) name.
    pub fn op(&mut self, op: &str, inputs: &[&str], attrs: Vec<Attr>) -> String {
        let out = format!("{}{}", op.to_ascii_lowercase(), self.counter);
        self.counter += 1;
        self.op_named(op, inputs, &out, attrs);
        out
    }

    /// Appends a node whose output has the given name (e.g. a graph output).
    pub fn op_named(&mut self, op: &str, inputs: &[&str], output: &str, attrs: Vec<Attr>) {
        self.nodes.push(Node {
            op: op.to_string(),
            inputs: inputs.iter().map(|s| s.to_string()).collect(),
            outputs: vec![output.to_string()],
            attrs,
        });
    }

    /// Serialises the graph as an ONNX ModelProto.
    pub fn to_model_bytes(&self, producer: &str) -> Vec<u8> {
        let mut graph = Vec::new();
        for n in &self.nodes {
            put_bytes(&mut graph, 1, &encode_node(n));
        }
        put_bytes(&mut graph, 2, self.name.as_bytes());
        for t in &self.initializers {
            put_bytes(&mut graph, 5, &encode_tensor(t));
        }
        for v in &self.inputs {
            put_bytes(&mut graph, 11, &encode_value_info(v));
        }
        for v in &self.outputs {
            put_bytes(&mut graph, 12, &encode_value_info(v));
        }
        let mut model = Vec::new();
        put_varint_field(&mut model, 1, IR_VERSION as u64);
        put_bytes(&mut model, 2, producer.as_bytes());
        put_bytes(&mut model, 7, &graph);
        let mut opset = Vec::new();
        put_bytes(&mut opset, 1, b"");
        put_varint_field(&mut opset, 2, OPSET as u64);
        put_bytes(&mut model, 8, &opset);
        model
    }
}

fn put_varint(buf: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        buf.push((v as u8) | 0x80);
        v >>= 7;
    }
    buf.push(v as u8);
}

fn put_key(buf: &mut Vec<u8>, field: u32, wire: u8) {
    put_varint(buf, (u64::from(field) << 3) | u64::from(wire));
}

fn put_varint_field(buf: &mut Vec<u8>, field: u32, v: u64) {
    put_key(buf, field, 0);
    put_varint(buf, v);
}

fn put_bytes(buf: &mut Vec<u8>, field: u32, bytes: &[u8]) {
    put_key(buf, field, 2);
    put_varint(buf, bytes.len() as u64);
    buf.extend_from_slice(bytes);
}

/// int64 as protobuf encodes it: two's complement in a varint.
fn i64_bits(v: i64) -> u64 {
    v as u64
}

fn encode_node(n: &Node) -> Vec<u8> {
    let mut b = Vec::new();
    for i in &n.inputs {
        put_bytes(&mut b, 1, i.as_bytes());
    }
    for o in &n.outputs {
        put_bytes(&mut b, 2, o.as_bytes());
    }
    put_bytes(&mut b, 3, n.outputs[0].as_bytes());
    put_bytes(&mut b, 4, n.op.as_bytes());
    for a in &n.attrs {
        put_bytes(&mut b, 5, &encode_attr(a));
    }
    b
}

fn encode_attr(a: &Attr) -> Vec<u8> {
    // AttributeProto: name 1, f 2, i 3, ints 8, type 20 (FLOAT 1, INT 2, INTS 7).
    let mut b = Vec::new();
    match a {
        Attr::Int(name, v) => {
            put_bytes(&mut b, 1, name.as_bytes());
            put_varint_field(&mut b, 3, i64_bits(*v));
            put_varint_field(&mut b, 20, 2);
        }
        Attr::Ints(name, vs) => {
            put_bytes(&mut b, 1, name.as_bytes());
            for v in vs {
                put_varint_field(&mut b, 8, i64_bits(*v));
            }
            put_varint_field(&mut b, 20, 7);
        }
        Attr::Float(name, v) => {
            put_bytes(&mut b, 1, name.as_bytes());
            put_key(&mut b, 2, 5);
            b.extend_from_slice(&v.to_le_bytes());
            put_varint_field(&mut b, 20, 1);
        }
    }
    b
}

fn encode_tensor(t: &Initializer) -> Vec<u8> {
    // TensorProto: dims 1, data_type 2, name 8, raw_data 9 (little-endian floats).
    let mut b = Vec::new();
    for d in &t.dims {
        put_varint_field(&mut b, 1, i64_bits(*d));
    }
    put_varint_field(&mut b, 2, FLOAT as u64);
    put_bytes(&mut b, 8, t.name.as_bytes());
    let raw: Vec<u8> = t.data.iter().flat_map(|v| v.to_le_bytes()).collect();
    put_bytes(&mut b, 9, &raw);
    b
}

fn encode_value_info(v: &ValueInfo) -> Vec<u8> {
    // ValueInfoProto{name 1, type 2: TypeProto{tensor_type 1: {elem_type 1, shape 2:
    // TensorShapeProto{dim 1: {dim_value 1 | dim_param 2}}}}}.
    let mut shape = Vec::new();
    for d in &v.dims {
        let mut dim = Vec::new();
        match d {
            Dim::Fixed(n) => put_varint_field(&mut dim, 1, i64_bits(*n)),
            Dim::Named(s) => put_bytes(&mut dim, 2, s.as_bytes()),
        }
        put_bytes(&mut shape, 1, &dim);
    }
    let mut tensor = Vec::new();
    put_varint_field(&mut tensor, 1, FLOAT as u64);
    put_bytes(&mut tensor, 2, &shape);
    let mut ty = Vec::new();
    put_bytes(&mut ty, 1, &tensor);
    let mut b = Vec::new();
    put_bytes(&mut b, 1, v.name.as_bytes());
    put_bytes(&mut b, 2, &ty);
    b
}

/// Iterations of the reference model's fill: each grows the filled region by one pixel.
pub const DIFFUSION_DEFAULT_ITERATIONS: usize = 16;

/// The reference inpainting model: LaMa's interface (`image` [1,3,H,W] in [0,1], `mask`
/// [1,1,H,W] with 1 = fill; output `output` [1,3,H,W]) computing an onion-peel normalised
/// diffusion: `iterations` times, every hole pixel takes the mean of the known or already filled
/// pixels in its 3×3 neighbourhood (AveragePool without padding counts, divided by the pooled
/// validity). `size`: fixed (width, height), or None for dynamic H and W. `output_scale`: 255
/// mimics exports that return bytes. Pixels outside the mask pass through unchanged (times the
/// scale).
pub fn diffusion_inpainter(
    iterations: usize,
    size: Option<(u32, u32)>,
    output_scale: f32,
) -> Vec<u8> {
    let (hd, wd) = match size {
        Some((w, h)) => (Dim::Fixed(i64::from(h)), Dim::Fixed(i64::from(w))),
        None => (Dim::Named("height".into()), Dim::Named("width".into())),
    };
    let mut g = Graph::new("parallax_diffusion_inpainter");
    let image = g.input(
        "image",
        vec![Dim::Fixed(1), Dim::Fixed(3), hd.clone(), wd.clone()],
    );
    let mask = g.input(
        "mask",
        vec![Dim::Fixed(1), Dim::Fixed(1), hd.clone(), wd.clone()],
    );
    let one = g.constant(&[], vec![1.0]);
    let eps = g.constant(&[], vec![DIFFUSION_EPS]);
    let pool = || {
        vec![
            Attr::Ints("kernel_shape", vec![3, 3]),
            Attr::Ints("pads", vec![1, 1, 1, 1]),
            Attr::Int("count_include_pad", 0),
        ]
    };
    let known = g.op("Sub", &[&one, &mask], vec![]);
    let base = g.op("Mul", &[&image, &known], vec![]);
    let mut x = base.clone();
    let mut valid = known.clone();
    for _ in 0..iterations {
        let num = g.op("AveragePool", &[&x], pool());
        let den = g.op("AveragePool", &[&valid], pool());
        let den_safe = g.op("Max", &[&den, &eps], vec![]);
        let fill = g.op("Div", &[&num, &den_safe], vec![]);
        let fill_hole = g.op("Mul", &[&fill, &mask], vec![]);
        x = g.op("Add", &[&base, &fill_hole], vec![]);
        valid = g.op("Sign", &[&den], vec![]);
    }
    if output_scale == 1.0 {
        g.op_named("Identity", &[&x], "output", vec![]);
    } else {
        let s = g.constant(&[], vec![output_scale]);
        g.op_named("Mul", &[&x, &s], "output", vec![]);
    }
    g.output("output", vec![Dim::Fixed(1), Dim::Fixed(3), hd, wd]);
    g.to_model_bytes("parallax")
}

/// Floor of the pooled validity in the reference model's division (pixels no fill has reached
/// yet give 0 / eps = 0).
pub const DIFFUSION_EPS: f32 = 1e-6;

/// The reference model computed directly (planar CHW, `c` channels), for checking the ONNX
/// Runtime path against: same operations in the same order, f32 throughout.
pub fn diffusion_reference(
    image: &[f32],
    mask: &[f32],
    c: usize,
    w: usize,
    h: usize,
    iterations: usize,
) -> Vec<f32> {
    let n = w * h;
    let known: Vec<f32> = mask.iter().map(|m| 1.0 - m).collect();
    let base: Vec<f32> = (0..c * n).map(|i| image[i] * known[i % n]).collect();
    let mut x = base.clone();
    let mut valid = known.clone();
    let pool = |src: &[f32], out: &mut [f32]| {
        for y in 0..h {
            for xx in 0..w {
                let mut s = 0.0f32;
                let mut cnt = 0.0f32;
                for yy in y.saturating_sub(1)..(y + 2).min(h) {
                    for xc in xx.saturating_sub(1)..(xx + 2).min(w) {
                        s += src[yy * w + xc];
                        cnt += 1.0;
                    }
                }
                out[y * w + xx] = s / cnt;
            }
        }
    };
    let mut num = vec![0.0f32; n];
    let mut den = vec![0.0f32; n];
    for _ in 0..iterations {
        pool(&valid, &mut den);
        let mut next = base.clone();
        for ch in 0..c {
            pool(&x[ch * n..(ch + 1) * n], &mut num);
            for i in 0..n {
                let fill = num[i] / den[i].max(DIFFUSION_EPS);
                next[ch * n + i] = base[ch * n + i] + fill * mask[i];
            }
        }
        x = next;
        for i in 0..n {
            valid[i] = if den[i] > 0.0 { 1.0 } else { 0.0 };
        }
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn varints_encode_as_protobuf_does() {
        let mut b = Vec::new();
        put_varint(&mut b, 300);
        assert_eq!(b, vec![0xAC, 0x02]);
        let mut b = Vec::new();
        put_varint(&mut b, i64_bits(-1));
        assert_eq!(b.len(), 10, "negative int64 takes 10 bytes: {b:?}");
    }

    #[test]
    fn reference_fills_a_hole_and_keeps_the_rest() {
        let (w, h) = (9usize, 7usize);
        let img: Vec<f32> = (0..3 * w * h)
            .map(|i| ((i % w) as f32) / w as f32)
            .collect();
        let mut mask = vec![0.0f32; w * h];
        mask[3 * w + 4] = 1.0;
        let out = diffusion_reference(&img, &mask, 3, w, h, 4);
        for ch in 0..3 {
            for i in 0..w * h {
                let k = ch * w * h + i;
                if mask[i] == 0.0 {
                    assert_eq!(out[k], img[k], "outside the hole at {k}");
                } else {
                    // Mean of the 8 known neighbours of a horizontal ramp: the ramp's value.
                    assert!(
                        (out[k] - img[k]).abs() < 1e-6,
                        "hole {k}: {} vs {}",
                        out[k],
                        img[k]
                    );
                }
            }
        }
    }
}
