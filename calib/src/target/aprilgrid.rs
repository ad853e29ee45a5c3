//! Kalibr-style AprilGrid appearance: tag36h11 tags with a 2-cell black border (10x10 cells,
//! tag_size = edge of the black square), white gaps of `spacing_ratio · tag_size`, and small black
//! squares at the gap crossings.
//!
//! Orientation (from the bench's real TUM VI AprilGrid detections, see `Target::Aprilgrid`): the
//! tag's canonical upright image maps to the board as x = x0 + s − mx, y = y0 + my, i.e. the
//! camera sees the printed face from the board's +z side.

use super::TAG36H11_CODES;

/// Data cells per side of a tag36h11 tag.
pub const TAG36H11_DATA_BITS: u32 = 6;
/// Black border cells per side (Kalibr grids use 2).
const BORDER_CELLS: u32 = 2;

/// Bit (1 = white) of data cell (col, row) of tag `id` in its canonical upright image.
pub fn tag_bit(id: usize, col: u32, row: u32) -> Option<bool> {
    let code = *TAG36H11_CODES.get(id)?;
    if col >= TAG36H11_DATA_BITS || row >= TAG36H11_DATA_BITS {
        return None;
    }
    let bit = 35 - (row * TAG36H11_DATA_BITS + col);
    Some((code >> bit) & 1 == 1)
}

pub(super) fn reflectance(
    x: f64,
    y: f64,
    tag_rows: u32,
    tag_cols: u32,
    s: f64,
    spacing_ratio: f64,
    first_id: u32,
) -> f32 {
    let gap = s * spacing_ratio;
    let pitch = s + gap;
    let (c, r) = ((x / pitch).floor(), (y / pitch).floor());
    let (lx, ly) = (x - c * pitch, y - r * pitch);
    let inside_grid =
        |cc: f64, rr: f64| cc >= 0.0 && rr >= 0.0 && cc < tag_cols as f64 && rr < tag_rows as f64;
    if lx < s && ly < s {
        if !inside_grid(c, r) {
            return 1.0;
        }
        let cells = (TAG36H11_DATA_BITS + 2 * BORDER_CELLS) as f64;
        let mx = ((s - lx) / s * cells).floor().clamp(0.0, cells - 1.0) as u32;
        let my = (ly / s * cells).floor().clamp(0.0, cells - 1.0) as u32;
        let data = BORDER_CELLS..BORDER_CELLS + TAG36H11_DATA_BITS;
        if !data.contains(&mx) || !data.contains(&my) {
            return 0.0;
        }
        let id = first_id as usize + (r as u32 * tag_cols + c as u32) as usize;
        return match tag_bit(id, mx - BORDER_CELLS, my - BORDER_CELLS) {
            Some(true) => 1.0,
            _ => 0.0,
        };
    }
    if lx >= s && ly >= s {
        // A gap crossing: black square if it lies between four (or at the edge, fewer) tags.
        let crossing_inside =
            c >= 0.0 && r >= 0.0 && c < (tag_cols - 1) as f64 && r < (tag_rows - 1) as f64;
        if crossing_inside {
            return 0.0;
        }
    }
    1.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tag_zero_has_black_border_and_known_bits() {
        // First row of tag 0's data cells, MSB first, from the generated table.
        let code = TAG36H11_CODES[0];
        let first_row: Vec<bool> = (0..6).map(|c| tag_bit(0, c, 0).unwrap()).collect();
        let expect: Vec<bool> = (0..6).map(|c| (code >> (35 - c)) & 1 == 1).collect();
        assert_eq!(first_row, expect);
        let s = 0.088;
        // Border cell (0,0) of the tag image is black; the point maps to board x ≈ s - small.
        assert_eq!(reflectance(s - 0.001, 0.001, 6, 6, s, 0.3, 0), 0.0);
        // Gap between tags 0 and 1 is white paper.
        assert_eq!(reflectance(s + 0.01, 0.02, 6, 6, s, 0.3, 0), 1.0);
        // Crossing between tags 0,1,6,7 is a black square.
        assert_eq!(reflectance(s + 0.01, s + 0.01, 6, 6, s, 0.3, 0), 0.0);
    }
}
