//! The LZ4 block format (lz4.org, `lz4_Block_format.md`): a greedy single-probe compressor
//! (what `lz4 -1` does) and a decoder that checks every length and offset against both
//! buffers, so hostile input ends in an error, never an out-of-bounds access. Written here
//! rather than depended on: the recorder needs only the block format.

/// Smallest match the format encodes.
const MIN_MATCH: usize = 4;
/// The last match must start at least this many bytes before the end of the input, and the
/// last [`LAST_LITERALS`] bytes are always literals (the format's end-of-block rules, which
/// let fast decoders copy in wide words).
const MF_LIMIT: usize = 12;
const LAST_LITERALS: usize = 5;
/// Farthest back a match may point (16-bit offset).
const MAX_OFFSET: usize = 65_535;
/// Hash table of 2^14 positions: 64 KiB of u32, inside L2, as `lz4 -1` sizes it.
const HASH_LOG: u32 = 14;

/// Why a block does not decode.
#[derive(Debug, PartialEq, Eq)]
pub enum Lz4Error {
    /// A length runs past the end of the input.
    Truncated,
    /// Output would exceed the declared size.
    Overflow,
    /// An offset of zero or before the start of the output.
    BadOffset,
}

impl std::fmt::Display for Lz4Error {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Lz4Error::Truncated => "block truncated (a length runs past its end)",
            Lz4Error::Overflow => "block decodes to more bytes than declared",
            Lz4Error::BadOffset => "match offset outside the decoded data",
        })
    }
}

#[inline(always)]
fn read_u32(b: &[u8], i: usize) -> u32 {
    u32::from_le_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]])
}

#[inline(always)]
fn hash(v: u32) -> usize {
    (v.wrapping_mul(2_654_435_761) >> (32 - HASH_LOG)) as usize
}

fn put_length(out: &mut Vec<u8>, mut n: usize) {
    while n >= 255 {
        out.push(255);
        n -= 255;
    }
    out.push(n as u8);
}

fn put_sequence(out: &mut Vec<u8>, literals: &[u8], offset: usize, match_len: usize) {
    let lit = literals.len();
    let ml = match_len - MIN_MATCH;
    let token = ((lit.min(15) as u8) << 4) | ml.min(15) as u8;
    out.push(token);
    if lit >= 15 {
        put_length(out, lit - 15);
    }
    out.extend_from_slice(literals);
    out.extend_from_slice(&(offset as u16).to_le_bytes());
    if ml >= 15 {
        put_length(out, ml - 15);
    }
}

/// Appends the LZ4 block of `input` to `out`.
pub fn compress(input: &[u8], out: &mut Vec<u8>) {
    let n = input.len();
    let mut anchor = 0;
    if n > MF_LIMIT {
        let mut table = vec![0u32; 1 << HASH_LOG];
        let match_limit = n - LAST_LITERALS;
        let mut i = 0;
        // Misses since the last match: after every 2^SKIP_LOG of them the scan strides one
        // byte further (LZ4's acceleration), so incompressible data costs few probes.
        const SKIP_LOG: u32 = 6;
        let mut misses = 0usize;
        while i + MF_LIMIT <= n {
            let v = read_u32(input, i);
            let h = hash(v);
            let cand = table[h] as usize;
            table[h] = i as u32;
            if cand < i && i - cand <= MAX_OFFSET && read_u32(input, cand) == v {
                let mut len = MIN_MATCH;
                while i + len < match_limit && input[cand + len] == input[i + len] {
                    len += 1;
                }
                put_sequence(out, &input[anchor..i], i - cand, len);
                i += len;
                anchor = i;
                misses = 0;
            } else {
                i += 1 + (misses >> SKIP_LOG);
                misses += 1;
            }
        }
    }
    // Last literals.
    let lit = n - anchor;
    out.push((lit.min(15) as u8) << 4);
    if lit >= 15 {
        put_length(out, lit - 15);
    }
    out.extend_from_slice(&input[anchor..]);
}

fn get_length(input: &[u8], pos: &mut usize, mut n: usize) -> Result<usize, Lz4Error> {
    loop {
        let b = *input.get(*pos).ok_or(Lz4Error::Truncated)?;
        *pos += 1;
        n = n.checked_add(b as usize).ok_or(Lz4Error::Overflow)?;
        if b != 255 {
            return Ok(n);
        }
    }
}

/// Decodes the block `input` into `out`, which must be exactly its decoded size; returns the
/// number of bytes written.
pub fn decompress_into(input: &[u8], out: &mut [u8]) -> Result<usize, Lz4Error> {
    let (mut ip, mut op) = (0usize, 0usize);
    while ip < input.len() {
        let token = input[ip];
        ip += 1;
        let mut lit = (token >> 4) as usize;
        if lit == 15 {
            lit = get_length(input, &mut ip, lit)?;
        }
        let src = input.get(ip..ip + lit).ok_or(Lz4Error::Truncated)?;
        let dst = out.get_mut(op..op + lit).ok_or(Lz4Error::Overflow)?;
        dst.copy_from_slice(src);
        ip += lit;
        op += lit;
        if ip == input.len() {
            break; // the last sequence has literals only
        }
        let off = input.get(ip..ip + 2).ok_or(Lz4Error::Truncated)?;
        let offset = u16::from_le_bytes([off[0], off[1]]) as usize;
        ip += 2;
        let mut ml = (token & 15) as usize;
        if ml == 15 {
            ml = get_length(input, &mut ip, ml)?;
        }
        ml += MIN_MATCH;
        if offset == 0 || offset > op {
            return Err(Lz4Error::BadOffset);
        }
        if op + ml > out.len() {
            return Err(Lz4Error::Overflow);
        }
        let start = op - offset;
        if offset >= ml {
            out.copy_within(start..start + ml, op);
        } else {
            // Overlapping: the match repeats the last `offset` bytes.
            for k in 0..ml {
                out[op + k] = out[start + k];
            }
        }
        op += ml;
    }
    Ok(op)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_and_refuses_hostile_blocks() {
        let mut rng = parallax_core::Rng::new(3);
        let cases: Vec<Vec<u8>> = vec![
            vec![],
            vec![7],
            b"abcabcabcabcabcabcabcabcabcabc".to_vec(),
            vec![0; 100_000],
            (0..70_000).map(|_| rng.next_u64() as u8).collect(),
            (0..200_000u32).map(|i| (i / 7 % 13) as u8).collect(),
        ];
        for c in &cases {
            let mut out = Vec::new();
            compress(c, &mut out);
            let mut back = vec![0; c.len()];
            assert_eq!(decompress_into(&out, &mut back), Ok(c.len()));
            assert!(&back == c, "{} bytes differ", c.len());
        }
        // 100 kB of zeros: one long match, close to 255x.
        let mut out = Vec::new();
        compress(&cases[3], &mut out);
        assert!(out.len() < 500, "{} bytes", out.len());
        let mut small = vec![0; 10];
        assert_eq!(decompress_into(&out, &mut small), Err(Lz4Error::Overflow));
        // Offset before the start; lengths past the end.
        assert_eq!(
            decompress_into(&[0x00, 0x05, 0x00], &mut [0; 16]),
            Err(Lz4Error::BadOffset)
        );
        assert_eq!(
            decompress_into(&[0xF0, 255, 255], &mut [0; 16]),
            Err(Lz4Error::Truncated)
        );
        assert_eq!(
            decompress_into(&[0x50, 1, 2], &mut [0; 16]),
            Err(Lz4Error::Truncated)
        );
    }
}
