//! Lossless frame codecs for the recorder's writer threads, in one self-describing container
//! (`.pxc` files) that every reader decodes through [`decode`].
//!
//! * **Rice** ([`Codec::Rice`]): each sample predicted from its same-colour neighbours (left,
//!   up, up-left) by LOCO-I's median edge detector, the residual folded to an unsigned value
//!   and Rice-coded with one parameter per block of [`BLOCK`] residuals. Interleaved channels
//!   (RGB) predict from the same channel; a colour-filter mosaic (Bayer) predicts from the
//!   same-colour sites two pixels left and two rows up. 8- and 16-bit samples.
//! * **LZ4** ([`Codec::Lz4`]): the raw little-endian samples as one LZ4 block ([`super::lz4`]).
//! * **Stored** ([`Codec::Stored`]): the raw samples, written when a codec would not shrink a
//!   frame (pure noise), so a `.pxc` file is never much larger than the raw frame.
//!
//! Layout: a [`HEADER_BYTES`]-byte header (magic `PXC1`, codec, bytes per sample, channels,
//! mosaic flag, width and height as little-endian u32), then the payload.
//!
//! Hostile input: [`read_header`] refuses, before anything is allocated, an image over the
//! pixel budget ([`parallax_core::limits::check_pixels`]) and a payload too short to hold the
//! pixels it declares: a Rice code spends at least one bit per sample, an LZ4 block at most
//! [`LZ4_MAX_EXPANSION`] output bytes per input byte, a stored payload exactly the raw size.
//! So a decoded image is at most 16 bytes per byte of a Rice file (8 for 8-bit) and
//! [`LZ4_MAX_EXPANSION`] per byte of an LZ4 file, and never over the pixel budget.

use std::path::Path;

use parallax_core::Image;
use thiserror::Error;

/// File extension of the container.
pub const EXTENSION: &str = "pxc";
/// First bytes of every container.
pub const MAGIC: &[u8; 4] = b"PXC1";
/// Magic, codec, bytes per sample, channels, mosaic flag, width, height.
pub const HEADER_BYTES: usize = 16;

/// Residuals sharing one Rice parameter. 32 adapts to an edge within a few pixels while the
/// 4-bit parameter costs 1/8 bit per sample.
pub const BLOCK: usize = 32;
/// Bits of each block's Rice parameter (k ≤ 15 covers 16-bit residuals).
const K_BITS: u32 = 4;
/// A quotient of this many zero bits or more is an escape: the folded residual follows in full
/// (`bits` bits). 24 keeps every code within 40 bits, so one 64-bit peek decodes any sample,
/// and an escape in a smooth block costs 24 + bits instead of an unbounded unary run.
const QMAX: u32 = 24;
/// Largest output an LZ4 block produces per input byte: a match's length grows by at most 255
/// per extension byte (LZ4 block format), plus slack for the minimum sequence.
pub const LZ4_MAX_EXPANSION: u64 = 256;

/// The codecs of the container.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Codec {
    Stored = 0,
    Rice = 1,
    Lz4 = 2,
}

impl Codec {
    fn from_byte(b: u8) -> Option<Codec> {
        Some(match b {
            0 => Codec::Stored,
            1 => Codec::Rice,
            2 => Codec::Lz4,
            _ => return None,
        })
    }
}

/// Decoding and encoding failures; the caller adds the file name.
#[derive(Debug, Error)]
pub enum CodecError {
    /// Not a container, or a header field out of range (names the field).
    #[error("PXC header: {0}")]
    Header(String),
    /// The header is valid but the pixels it declares are refused (pixel budget).
    #[error(transparent)]
    Limit(#[from] parallax_core::limits::LimitError),
    /// The payload is shorter than its pixels need, or its codes are invalid.
    #[error("PXC {codec:?} payload: {what}")]
    Payload { codec: Codec, what: String },
    /// The samples handed to the encoder do not match the declared size.
    #[error("PXC encoder: {0}")]
    Input(String),
}

/// Sample arrangement: interleaved channels, or a 2×2 colour-filter mosaic of one channel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Layout {
    /// Interleaved samples per pixel, 1..=4.
    pub channels: u8,
    /// A Bayer-type mosaic: same-colour neighbours are two pixels and two rows away
    /// (`channels` must be 1).
    pub mosaic: bool,
}

impl Layout {
    pub const MONO: Layout = Layout {
        channels: 1,
        mosaic: false,
    };
    pub const MOSAIC: Layout = Layout {
        channels: 1,
        mosaic: true,
    };
    /// Interleaved `channels`.
    pub fn interleaved(channels: u8) -> Layout {
        Layout {
            channels,
            mosaic: false,
        }
    }
    /// (samples to the same-colour left neighbour, rows to the same-colour upper neighbour).
    fn steps(self) -> (usize, usize) {
        if self.mosaic {
            (2, 2)
        } else {
            (self.channels as usize, 1)
        }
    }
}

/// Samples to encode, row-major, interleaved.
#[derive(Clone, Copy, Debug)]
pub enum Samples<'a> {
    U8(&'a [u8]),
    U16(&'a [u16]),
}

/// A decoded container.
#[derive(Clone, Debug, PartialEq)]
pub enum Decoded {
    U8(Image<u8>),
    U16(Image<u16>),
}

/// A validated header.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Header {
    pub codec: Codec,
    pub sample_bytes: u8,
    pub layout: Layout,
    pub width: u32,
    pub height: u32,
}

impl Header {
    /// Samples in the image.
    pub fn samples(&self) -> u64 {
        u64::from(self.width) * u64::from(self.height) * u64::from(self.layout.channels)
    }
    /// Bytes of the raw samples.
    pub fn raw_bytes(&self) -> u64 {
        self.samples() * u64::from(self.sample_bytes)
    }
    fn write(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(MAGIC);
        out.push(self.codec as u8);
        out.push(self.sample_bytes);
        out.push(self.layout.channels);
        out.push(u8::from(self.layout.mosaic));
        out.extend_from_slice(&self.width.to_le_bytes());
        out.extend_from_slice(&self.height.to_le_bytes());
    }
}

/// Parses and checks the header of `bytes` against the pixel budget and the payload length
/// (see the module doc): nothing is allocated before this passes.
pub fn read_header(bytes: &[u8]) -> Result<Header, CodecError> {
    let bad = |m: String| CodecError::Header(m);
    if bytes.len() < HEADER_BYTES {
        return Err(bad(format!(
            "{} bytes, shorter than the {HEADER_BYTES}-byte header",
            bytes.len()
        )));
    }
    if &bytes[0..4] != MAGIC {
        return Err(bad("not a PXC1 file (magic)".into()));
    }
    let codec = Codec::from_byte(bytes[4]).ok_or_else(|| bad(format!("codec {}", bytes[4])))?;
    let sample_bytes = bytes[5];
    if !matches!(sample_bytes, 1 | 2) {
        return Err(bad(format!("bytes per sample {sample_bytes} (1 or 2)")));
    }
    let channels = bytes[6];
    if !(1..=4).contains(&channels) {
        return Err(bad(format!("channels {channels} (1 to 4)")));
    }
    let mosaic = match bytes[7] {
        0 => false,
        1 if channels == 1 => true,
        m => return Err(bad(format!("mosaic flag {m} with {channels} channels"))),
    };
    let le32 = |o: usize| u32::from_le_bytes([bytes[o], bytes[o + 1], bytes[o + 2], bytes[o + 3]]);
    let (width, height) = (le32(8), le32(12));
    if width == 0 || height == 0 {
        return Err(bad(format!("{width}x{height} pixels")));
    }
    parallax_core::limits::check_pixels(
        Path::new("PXC header"),
        u64::from(width),
        u64::from(height),
    )?;
    let h = Header {
        codec,
        sample_bytes,
        layout: Layout { channels, mosaic },
        width,
        height,
    };
    let payload = (bytes.len() - HEADER_BYTES) as u64;
    let short = |need: String| CodecError::Payload {
        codec,
        what: format!(
            "{payload} bytes cannot hold {width}x{height}x{channels} samples ({need}): \
             truncated, or a decompression bomb"
        ),
    };
    match codec {
        Codec::Stored if payload != h.raw_bytes() => {
            return Err(short(format!("stored needs exactly {}", h.raw_bytes())))
        }
        Codec::Rice if payload.saturating_mul(8) < h.samples() => {
            return Err(short("at least one bit per sample".into()))
        }
        Codec::Lz4 if payload.saturating_mul(LZ4_MAX_EXPANSION) < h.raw_bytes() => {
            return Err(short(format!("LZ4 expands at most {LZ4_MAX_EXPANSION}x")))
        }
        _ => {}
    }
    Ok(h)
}

/// Encodes `width × height` pixels of `layout` with `codec` into `out` (cleared first). Falls
/// back to [`Codec::Stored`] when the codec would not shrink the frame.
pub fn encode(
    codec: Codec,
    width: u32,
    height: u32,
    layout: Layout,
    samples: Samples<'_>,
    out: &mut Vec<u8>,
) -> Result<(), CodecError> {
    let (n, sample_bytes) = match samples {
        Samples::U8(s) => (s.len(), 1u8),
        Samples::U16(s) => (s.len(), 2u8),
    };
    if !(1..=4).contains(&layout.channels) || (layout.mosaic && layout.channels != 1) {
        return Err(CodecError::Input(format!("layout {layout:?}")));
    }
    let want = width as usize * height as usize * layout.channels as usize;
    if n != want || n == 0 {
        return Err(CodecError::Input(format!(
            "{n} samples for {width}x{height}x{}",
            layout.channels
        )));
    }
    let mut h = Header {
        codec,
        sample_bytes,
        layout,
        width,
        height,
    };
    out.clear();
    h.write(out);
    let (sx, sy) = layout.steps();
    let row_len = width as usize * layout.channels as usize;
    match (codec, samples) {
        (Codec::Rice, Samples::U8(s)) => rice_encode(s, row_len, sx, sy, out),
        (Codec::Rice, Samples::U16(s)) => rice_encode(s, row_len, sx, sy, out),
        (Codec::Lz4, Samples::U8(s)) => lz4_encode(s, out),
        (Codec::Lz4, Samples::U16(s)) => {
            let le: Vec<u8> = s.iter().flat_map(|v| v.to_le_bytes()).collect();
            lz4_encode(&le, out)
        }
        (Codec::Stored, _) => {}
    }
    let raw = h.raw_bytes() as usize;
    if codec == Codec::Stored || out.len() - HEADER_BYTES >= raw {
        h.codec = Codec::Stored;
        out.clear();
        h.write(out);
        match samples {
            Samples::U8(s) => out.extend_from_slice(s),
            Samples::U16(s) => out.extend(s.iter().flat_map(|v| v.to_le_bytes())),
        }
    }
    Ok(())
}

/// Decodes a container (header checked first, see [`read_header`]).
pub fn decode(bytes: &[u8]) -> Result<Decoded, CodecError> {
    let h = read_header(bytes)?;
    let payload = &bytes[HEADER_BYTES..];
    let (w, hh, ch) = (h.width, h.height, u32::from(h.layout.channels));
    let n = h.samples() as usize;
    let (sx, sy) = h.layout.steps();
    let row_len = w as usize * ch as usize;
    let perr = |what: String| CodecError::Payload {
        codec: h.codec,
        what,
    };
    let bytes_le = |payload: &[u8]| -> Decoded {
        if h.sample_bytes == 1 {
            Decoded::U8(Image {
                width: w,
                height: hh,
                channels: ch,
                data: payload.to_vec(),
            })
        } else {
            Decoded::U16(Image {
                width: w,
                height: hh,
                channels: ch,
                data: payload
                    .chunks_exact(2)
                    .map(|c| u16::from_le_bytes([c[0], c[1]]))
                    .collect(),
            })
        }
    };
    match h.codec {
        Codec::Stored => Ok(bytes_le(payload)),
        Codec::Lz4 => {
            let mut raw = vec![0u8; h.raw_bytes() as usize];
            let got =
                super::lz4::decompress_into(payload, &mut raw).map_err(|e| perr(e.to_string()))?;
            if got != raw.len() {
                return Err(perr(format!("{got} bytes decoded, {} declared", raw.len())));
            }
            if h.sample_bytes == 1 {
                // The decoded buffer is the image: no second copy at the peak.
                return Ok(Decoded::U8(Image {
                    width: w,
                    height: hh,
                    channels: ch,
                    data: raw,
                }));
            }
            Ok(bytes_le(&raw))
        }
        Codec::Rice if h.sample_bytes == 1 => {
            let mut data = vec![0u8; n];
            rice_decode(payload, &mut data, row_len, sx, sy).map_err(perr)?;
            Ok(Decoded::U8(Image {
                width: w,
                height: hh,
                channels: ch,
                data,
            }))
        }
        Codec::Rice => {
            let mut data = vec![0u16; n];
            rice_decode(payload, &mut data, row_len, sx, sy).map_err(perr)?;
            Ok(Decoded::U16(Image {
                width: w,
                height: hh,
                channels: ch,
                data,
            }))
        }
    }
}

fn lz4_encode(raw: &[u8], out: &mut Vec<u8>) {
    super::lz4::compress(raw, out);
}

/// 8- or 16-bit samples, worked on as u32.
trait Sample: Copy + Default {
    const BITS: u32;
    fn get(self) -> u32;
    fn put(v: u32) -> Self;
}

impl Sample for u8 {
    const BITS: u32 = 8;
    #[inline(always)]
    fn get(self) -> u32 {
        u32::from(self)
    }
    #[inline(always)]
    fn put(v: u32) -> Self {
        v as u8
    }
}

impl Sample for u16 {
    const BITS: u32 = 16;
    #[inline(always)]
    fn get(self) -> u32 {
        u32::from(self)
    }
    #[inline(always)]
    fn put(v: u32) -> Self {
        v as u16
    }
}

/// LOCO-I's median edge detector: the left or upper neighbour across an edge, the planar
/// estimate `a + b − c` elsewhere.
#[inline(always)]
fn med(a: u32, b: u32, c: u32) -> u32 {
    let (mn, mx) = if a < b { (a, b) } else { (b, a) };
    if c >= mx {
        mn
    } else if c <= mn {
        mx
    } else {
        a + b - c
    }
}

/// Residual `x − p` modulo 2^bits folded to [0, 2^bits): 0, −1, 1, −2, … → 0, 1, 2, 3, …
#[inline(always)]
fn fold(x: u32, p: u32, bits: u32) -> u32 {
    let m = (1u32 << bits) - 1;
    let d = x.wrapping_sub(p) & m;
    let half = 1u32 << (bits - 1);
    if d < half {
        d << 1
    } else {
        (((1u32 << bits) - d) << 1) - 1
    }
}

/// Inverse of [`fold`]: the sample from its prediction and folded residual.
#[inline(always)]
fn unfold(u: u32, p: u32, bits: u32) -> u32 {
    let m = (1u32 << bits) - 1;
    let d = if u & 1 == 0 {
        u >> 1
    } else {
        (1u32 << bits).wrapping_sub((u + 1) >> 1)
    };
    p.wrapping_add(d) & m
}

/// The prediction in the rows without a same-colour row above: the same-colour left
/// neighbour, or mid-scale for the first samples.
#[inline(always)]
fn predict_top<T: Sample>(row: &[T], x: usize, sx: usize) -> u32 {
    if x >= sx {
        row[x - sx].get()
    } else {
        1 << (T::BITS - 1)
    }
}

fn rice_encode<T: Sample>(data: &[T], row_len: usize, sx: usize, sy: usize, out: &mut Vec<u8>) {
    let bits = T::BITS;
    let mut res = vec![0u32; row_len];
    let mut bw = BitWriter::new(out);
    for (y, row) in data.chunks_exact(row_len).enumerate() {
        let first = sx.min(row_len);
        if y >= sy {
            let up = &data[(y - sy) * row_len..][..row_len];
            for x in 0..first {
                res[x] = fold(row[x].get(), up[x].get(), bits);
            }
            // The hot loop: no branches on position, indices the optimiser can check once.
            for (x, r) in res.iter_mut().enumerate().skip(first) {
                let p = med(row[x - sx].get(), up[x].get(), up[x - sx].get());
                *r = fold(row[x].get(), p, bits);
            }
        } else {
            for (x, r) in res.iter_mut().enumerate() {
                *r = fold(row[x].get(), predict_top(row, x, sx), bits);
            }
        }
        for block in res.chunks(BLOCK) {
            let sum: u32 = block.iter().sum();
            let mean = sum / block.len() as u32;
            // floor(log2(mean)): the Rice parameter near-optimal for a geometric source.
            let k = if mean == 0 {
                0
            } else {
                (31 - mean.leading_zeros()).min(bits - 1)
            };
            bw.put(k, K_BITS);
            let low = (1u32 << k) - 1;
            for &u in block {
                let q = u >> k;
                if q < QMAX {
                    let len = q + 1 + k;
                    let code = (1u32 << k) | (u & low);
                    if len <= 32 {
                        bw.put(code, len);
                    } else {
                        bw.put(0, q);
                        bw.put(code, k + 1);
                    }
                } else {
                    bw.put(0, QMAX);
                    bw.put(u, bits);
                }
            }
        }
    }
    bw.finish();
}

fn rice_decode<T: Sample>(
    payload: &[u8],
    data: &mut [T],
    row_len: usize,
    sx: usize,
    sy: usize,
) -> Result<(), String> {
    let bits = T::BITS;
    let total_bits = payload.len() as u64 * 8;
    let mut br = BitReader {
        data: payload,
        pos: 0,
    };
    let mut res = vec![0u32; row_len];
    let rows = data.len() / row_len;
    let first = sx.min(row_len);
    for y in 0..rows {
        let mut over = 0u32;
        for block in res.chunks_mut(BLOCK) {
            let w = br.peek();
            let k = (w >> (64 - K_BITS)) as u32;
            br.pos += u64::from(K_BITS);
            if k >= bits {
                return Err(format!(
                    "row {y}: Rice parameter {k} for {bits}-bit samples"
                ));
            }
            let low = (1u64 << k) - 1;
            for r in block.iter_mut() {
                let w = br.peek();
                let z = w.leading_zeros();
                if z < QMAX {
                    let len = z + 1 + k;
                    *r = (((w >> (64 - len)) & low) | (u64::from(z) << k)) as u32;
                    br.pos += u64::from(len);
                } else {
                    *r = ((w << QMAX) >> (64 - bits)) as u32;
                    br.pos += u64::from(QMAX + bits);
                }
                over |= *r >> bits;
            }
        }
        if br.pos > total_bits {
            return Err(format!(
                "truncated in row {y} of {rows} ({} bits read, {total_bits} present)",
                br.pos
            ));
        }
        if over != 0 {
            return Err(format!("row {y}: a residual out of the {bits}-bit range"));
        }
        let (done, rest) = data.split_at_mut(y * row_len);
        let row = &mut rest[..row_len];
        if y >= sy {
            let up = &done[(y - sy) * row_len..][..row_len];
            for x in 0..first {
                row[x] = T::put(unfold(res[x], up[x].get(), bits));
            }
            for x in first..row_len {
                let p = med(row[x - sx].get(), up[x].get(), up[x - sx].get());
                row[x] = T::put(unfold(res[x], p, bits));
            }
        } else {
            for x in 0..row_len {
                let p = predict_top(row, x, sx);
                row[x] = T::put(unfold(res[x], p, bits));
            }
        }
    }
    Ok(())
}

/// MSB-first bit writer: holds fewer than 32 pending bits between calls.
struct BitWriter<'a> {
    out: &'a mut Vec<u8>,
    acc: u64,
    nbits: u32,
}

impl<'a> BitWriter<'a> {
    fn new(out: &'a mut Vec<u8>) -> Self {
        BitWriter {
            out,
            acc: 0,
            nbits: 0,
        }
    }
    /// Appends the low `len` (≤ 32) bits of `v` (higher bits of `v` must be zero).
    #[inline(always)]
    fn put(&mut self, v: u32, len: u32) {
        self.acc = (self.acc << len) | u64::from(v);
        self.nbits += len;
        if self.nbits >= 32 {
            self.nbits -= 32;
            let word = (self.acc >> self.nbits) as u32;
            self.out.extend_from_slice(&word.to_be_bytes());
        }
    }
    fn finish(self) {
        let n = self.nbits;
        if n > 0 {
            let word = ((self.acc << (64 - n)) >> 32) as u32;
            let bytes = word.to_be_bytes();
            self.out.extend_from_slice(&bytes[..n.div_ceil(8) as usize]);
        }
    }
}

/// MSB-first bit reader; past the end it reads zeros (the caller checks `pos`).
struct BitReader<'a> {
    data: &'a [u8],
    pos: u64,
}

impl BitReader<'_> {
    /// The next 57 or more bits, left-aligned.
    #[inline(always)]
    fn peek(&self) -> u64 {
        let byte = (self.pos >> 3) as usize;
        let word = match self.data.get(byte..byte + 8) {
            Some(s) => u64::from_be_bytes([s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7]]),
            None => {
                let mut b = [0u8; 8];
                for (i, v) in b.iter_mut().enumerate() {
                    *v = self.data.get(byte + i).copied().unwrap_or(0);
                }
                u64::from_be_bytes(b)
            }
        };
        word << (self.pos & 7)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use parallax_core::Rng;

    fn noisy_u8(w: usize, h: usize, seed: u64) -> Vec<u8> {
        let mut rng = Rng::new(seed);
        (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                let v = 100.0 + 60.0 * ((x as f64 * 0.05).sin() * (y as f64 * 0.03).cos());
                (v + rng.gauss(2.0)).clamp(0.0, 255.0) as u8
            })
            .collect()
    }

    fn round_trip(codec: Codec, w: u32, h: u32, layout: Layout, s: Samples<'_>) -> usize {
        let mut out = Vec::new();
        encode(codec, w, h, layout, s, &mut out).unwrap();
        let back = decode(&out).unwrap();
        match (s, back) {
            (Samples::U8(a), Decoded::U8(b)) => {
                assert_eq!(
                    (b.width, b.height, b.channels),
                    (w, h, layout.channels as u32)
                );
                assert!(a == b.data.as_slice(), "{codec:?} {layout:?} 8-bit differs");
            }
            (Samples::U16(a), Decoded::U16(b)) => {
                assert_eq!(
                    (b.width, b.height, b.channels),
                    (w, h, layout.channels as u32)
                );
                assert!(
                    a == b.data.as_slice(),
                    "{codec:?} {layout:?} 16-bit differs"
                );
            }
            (_, b) => panic!("{codec:?}: decoded the wrong sample type {b:?}"),
        }
        out.len()
    }

    /// Every codec, layout and depth round-trips exactly, including sizes that are not a
    /// multiple of the block, one-pixel images and the extreme values.
    #[test]
    fn every_codec_round_trips() {
        let mut rng = Rng::new(7);
        for (w, h) in [(1, 1), (2, 3), (5, 1), (33, 7), (64, 48)] {
            for ch in [1u8, 3] {
                for mosaic in [false, true] {
                    if mosaic && ch != 1 {
                        continue;
                    }
                    let layout = Layout {
                        channels: ch,
                        mosaic,
                    };
                    let n = (w * h) as usize * ch as usize;
                    let smooth = noisy_u8(n, 1, 3);
                    let random: Vec<u8> = (0..n).map(|_| rng.next_u64() as u8).collect();
                    let extremes: Vec<u8> =
                        (0..n).map(|i| if i % 3 == 0 { 255 } else { 0 }).collect();
                    let deep: Vec<u16> = (0..n)
                        .map(|i| (i as u16).wrapping_mul(2731) ^ (rng.next_u64() as u16 & 0x3f))
                        .collect();
                    let full16: Vec<u16> =
                        (0..n).map(|i| if i % 2 == 0 { 65535 } else { 0 }).collect();
                    for codec in [Codec::Rice, Codec::Lz4, Codec::Stored] {
                        for s in [&smooth, &random, &extremes] {
                            round_trip(codec, w, h, layout, Samples::U8(s));
                        }
                        for s in [&deep, &full16] {
                            round_trip(codec, w, h, layout, Samples::U16(s));
                        }
                    }
                }
            }
        }
    }

    /// A smooth image with sensor-like noise compresses; pure noise is stored, barely larger
    /// than raw.
    #[test]
    fn rice_compresses_smooth_images_and_stores_noise() {
        let (w, h) = (256u32, 128u32);
        let img = noisy_u8(w as usize, h as usize, 1);
        let n = round_trip(Codec::Rice, w, h, Layout::MONO, Samples::U8(&img));
        let ratio = img.len() as f64 / n as f64;
        // σ = 2 DN noise: ~3.5 bits per sample of entropy in the residual, so well over 1.8.
        const MIN_RATIO: f64 = 1.8;
        assert!(ratio >= MIN_RATIO, "ratio {ratio:.2} < {MIN_RATIO}");
        let mut rng = Rng::new(2);
        let noise: Vec<u8> = (0..img.len()).map(|_| rng.next_u64() as u8).collect();
        let n = round_trip(Codec::Rice, w, h, Layout::MONO, Samples::U8(&noise));
        assert_eq!(n, noise.len() + HEADER_BYTES, "noise is stored");
    }

    /// A mosaic predicts from same-colour sites: on a Bayer-like pattern (colours alternating
    /// every pixel, smooth within a colour) it beats the plain neighbour predictor.
    #[test]
    fn mosaic_prediction_beats_plain_on_a_bayer_pattern() {
        let (w, h) = (128u32, 64u32);
        let base = noisy_u8(w as usize, h as usize, 4);
        let cfa: Vec<u8> = base
            .iter()
            .enumerate()
            .map(|(i, &v)| {
                let (x, y) = (i % w as usize, i / w as usize);
                let gain = [0.3, 0.9, 0.9, 0.5][(y % 2) * 2 + x % 2];
                (v as f64 * gain) as u8
            })
            .collect();
        let plain = round_trip(Codec::Rice, w, h, Layout::MONO, Samples::U8(&cfa));
        let mosaic = round_trip(Codec::Rice, w, h, Layout::MOSAIC, Samples::U8(&cfa));
        assert!(mosaic < plain, "mosaic {mosaic} bytes >= plain {plain}");
    }

    /// Seeded fuzz: valid frames of every codec with random bytes flipped and random cuts
    /// never panic, and whatever decodes is within the codec's expansion bound of its file.
    #[test]
    fn mangled_frames_never_panic_and_stay_bounded() {
        const CASES: usize = 400;
        let mut rng = Rng::new(11);
        let img = noisy_u8(48, 20, 9);
        let deep: Vec<u16> = img.iter().map(|&v| u16::from(v) * 13).collect();
        let mut files = Vec::new();
        for codec in [Codec::Rice, Codec::Lz4, Codec::Stored] {
            let mut a = Vec::new();
            encode(codec, 48, 20, Layout::MONO, Samples::U8(&img), &mut a).unwrap();
            let mut b = Vec::new();
            encode(
                codec,
                24,
                20,
                Layout::interleaved(2),
                Samples::U16(&deep),
                &mut b,
            )
            .unwrap();
            files.push(a);
            files.push(b);
        }
        for case in 0..CASES {
            let mut f = files[case % files.len()].clone();
            for _ in 0..1 + rng.next_u64() % 4 {
                let i = (rng.next_u64() as usize) % f.len();
                f[i] ^= rng.next_u64() as u8 | 1;
            }
            if rng.next_u64().is_multiple_of(3) {
                let cut = (rng.next_u64() as usize) % f.len();
                f.truncate(cut);
            }
            if let Ok(d) = decode(&f) {
                let out = match &d {
                    Decoded::U8(i) => i.data.len(),
                    Decoded::U16(i) => 2 * i.data.len(),
                } as u64;
                assert!(
                    out <= (f.len() as u64).saturating_mul(LZ4_MAX_EXPANSION),
                    "case {case}: {out} bytes from a {}-byte file",
                    f.len()
                );
            }
        }
    }

    /// Headers that declare more pixels than the budget or than the payload can hold are
    /// refused before anything is allocated; truncated and corrupt payloads are errors.
    #[test]
    fn bombs_and_truncation_are_refused() {
        let header = |codec: u8, sb: u8, ch: u8, w: u32, h: u32| {
            let mut b = MAGIC.to_vec();
            b.extend_from_slice(&[codec, sb, ch, 0]);
            b.extend_from_slice(&w.to_le_bytes());
            b.extend_from_slice(&h.to_le_bytes());
            b
        };
        // Over the pixel budget.
        let e = decode(&header(1, 1, 1, 100_000, 100_000)).unwrap_err();
        assert!(matches!(e, CodecError::Limit(_)), "{e}");
        // Within the budget, payload far too short for each codec.
        for codec in [0u8, 1, 2] {
            let mut b = header(codec, 2, 3, 10_000, 10_000);
            b.extend_from_slice(&[0u8; 64]);
            let e = decode(&b).unwrap_err().to_string();
            assert!(e.contains("cannot hold"), "codec {codec}: {e}");
        }
        for (bad, what) in [
            (header(9, 1, 1, 4, 4), "codec"),
            (header(1, 3, 1, 4, 4), "bytes per sample"),
            (header(1, 1, 0, 4, 4), "channels"),
            (header(1, 1, 1, 0, 4), "0x4"),
            (b"PNG?".to_vec(), "shorter"),
        ] {
            let e = decode(&bad).unwrap_err().to_string();
            assert!(e.contains(what), "{what}: {e}");
        }
        // A real frame cut short, and one with its parameter bits corrupted.
        let img = noisy_u8(64, 64, 5);
        let mut out = Vec::new();
        encode(
            Codec::Rice,
            64,
            64,
            Layout::MONO,
            Samples::U8(&img),
            &mut out,
        )
        .unwrap();
        let cut = &out[..HEADER_BYTES + (out.len() - HEADER_BYTES) * 2 / 3];
        let e = decode(cut).unwrap_err().to_string();
        assert!(e.contains("truncated"), "{e}");
        let mut lz = Vec::new();
        encode(Codec::Lz4, 64, 64, Layout::MONO, Samples::U8(&img), &mut lz).unwrap();
        if lz[4] == Codec::Lz4 as u8 {
            let cut = &lz[..lz.len() - 10];
            assert!(decode(cut).is_err(), "truncated LZ4 block decoded");
        }
    }
}
