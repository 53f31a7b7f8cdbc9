//! Byte- and text-level mutations, stacked 1 to 8 at a time, as AFL's havoc stage does.

/// A small, fast, seeded generator (xorshift64*).
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed.wrapping_mul(0x9e3779b97f4a7c15) | 1)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545f4914f6cdd1d)
    }

    /// Uniform in 0..n (n ≥ 1).
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n.max(1) as u64) as usize
    }

    pub fn byte(&mut self) -> u8 {
        self.next_u64() as u8
    }

    pub fn chance(&mut self, one_in: usize) -> bool {
        self.below(one_in) == 0
    }

    pub fn pick<'a, T>(&mut self, items: &'a [T]) -> &'a T {
        &items[self.below(items.len())]
    }
}

/// Integers that sit on the boundaries parsers get wrong.
pub const INTERESTING: [u64; 16] = [
    0,
    1,
    2,
    0x7f,
    0x80,
    0xff,
    0x100,
    0x7fff,
    0xffff,
    0x10000,
    0x7fff_ffff,
    0xffff_ffff,
    0x1_0000_0000,
    0x7fff_ffff_ffff_ffff,
    u64::MAX,
    u64::MAX - 1,
];

/// Numbers in text form for text formats (JSON, TOML).
pub const INTERESTING_TEXT: [&str; 18] = [
    "0",
    "-1",
    "1",
    "2",
    "255",
    "65536",
    "4294967296",
    "18446744073709551615",
    "18446744073709551616",
    "-9223372036854775808",
    "1e308",
    "1e309",
    "-1e308",
    "1e-320",
    "0.5",
    "nan",
    "inf",
    "100000000000",
];

/// A random non-empty range of a non-empty input: (start, length), mostly short.
fn span(len: usize, rng: &mut Rng) -> (usize, usize) {
    let start = rng.below(len);
    let cap = if rng.chance(4) { 4096 } else { 32 };
    (start, 1 + rng.below((len - start).min(cap)))
}

/// One mutation of `data` in place; `other` is another corpus entry, for splicing.
fn mutate_once(data: &mut Vec<u8>, other: &[u8], rng: &mut Rng) {
    if data.is_empty() {
        data.extend((0..1 + rng.below(16)).map(|_| rng.byte()));
        return;
    }
    let len = data.len();
    match rng.below(13) {
        0 => {
            let i = rng.below(len);
            data[i] ^= 1 << rng.below(8);
        }
        1 => {
            let i = rng.below(len);
            data[i] = rng.byte();
        }
        2 | 3 => {
            // An interesting integer of 1, 2, 4 or 8 bytes, either byte order.
            let width = 1 << rng.below(4);
            let v = *rng.pick(&INTERESTING);
            let bytes = if rng.chance(2) { v.to_le_bytes() } else { v.to_be_bytes() };
            let chunk: Vec<u8> =
                if rng.chance(2) { bytes[..width].to_vec() } else { bytes[8 - width..].to_vec() };
            let i = rng.below(len);
            for (k, b) in chunk.into_iter().enumerate() {
                if let Some(d) = data.get_mut(i + k) {
                    *d = b;
                }
            }
        }
        4 => {
            let i = rng.below(len);
            let delta = 1 + rng.below(35) as u8;
            data[i] = if rng.chance(2) { data[i].wrapping_add(delta) } else { data[i].wrapping_sub(delta) };
        }
        5 => {
            let (s, n) = span(len, rng);
            data.drain(s..s + n);
        }
        6 => {
            let (s, n) = span(len, rng);
            let copy = data[s..s + n].to_vec();
            let at = rng.below(data.len() + 1);
            data.splice(at..at, copy);
        }
        7 => {
            let at = rng.below(len + 1);
            let n = 1 + rng.below(16);
            let fill: Vec<u8> =
                if rng.chance(2) { vec![rng.byte(); n] } else { (0..n).map(|_| rng.byte()).collect() };
            data.splice(at..at, fill);
        }
        8 => {
            let (s, n) = span(len, rng);
            let (d, _) = span(len, rng);
            let copy = data[s..s + n].to_vec();
            for (k, b) in copy.into_iter().enumerate() {
                if let Some(x) = data.get_mut(d + k) {
                    *x = b;
                }
            }
        }
        9 => {
            // Splice: a prefix of this entry, a suffix of another.
            if !other.is_empty() {
                let cut = rng.below(len);
                let from = rng.below(other.len());
                data.truncate(cut);
                data.extend_from_slice(&other[from..]);
            }
        }
        10 => {
            data.truncate(rng.below(len));
        }
        11 | 12 => mutate_text(data, rng),
        _ => unreachable!("13 mutations"),
    }
}

/// A mutation for text formats: a number replaced by an interesting one, a line deleted or
/// duplicated, or a structural character inserted. Binary data is left to the byte mutations.
fn mutate_text(data: &mut Vec<u8>, rng: &mut Rng) {
    let Ok(text) = std::str::from_utf8(data) else {
        let i = rng.below(data.len());
        data[i] = *rng.pick(b"{}[]\",:=\n\\0-.eE");
        return;
    };
    let mut text = text.to_string();
    match rng.below(4) {
        0 => {
            // Replace the n-th run of digits.
            let runs: Vec<(usize, usize)> = {
                let b = text.as_bytes();
                let mut runs = Vec::new();
                let mut i = 0;
                while i < b.len() {
                    if b[i].is_ascii_digit() {
                        let s = i;
                        while i < b.len() && (b[i].is_ascii_digit() || b[i] == b'.') {
                            i += 1;
                        }
                        runs.push((s, i));
                    } else {
                        i += 1;
                    }
                }
                runs
            };
            if runs.is_empty() {
                return;
            }
            let (s, e) = *rng.pick(&runs);
            let number = *rng.pick(&INTERESTING_TEXT);
            text.replace_range(s..e, number);
        }
        1 | 2 => {
            let lines: Vec<&str> = text.split_inclusive('\n').collect();
            if lines.is_empty() {
                return;
            }
            let i = rng.below(lines.len());
            let mut out: Vec<&str> = lines.clone();
            if rng.chance(2) {
                out.remove(i);
            } else {
                out.insert(rng.below(lines.len() + 1), lines[i]);
            }
            text = out.concat();
        }
        _ => {
            let at = (0..=text.len())
                .filter(|&i| text.is_char_boundary(i))
                .nth(rng.below(text.len() + 1))
                .unwrap_or(0);
            let piece = *rng.pick(&[
                "{", "}", "[", "]", "\"", ",", ":", "=", "\n", "\\", "\u{0}", "é", "[[x]]\n", "null",
            ]);
            text.insert_str(at, piece);
        }
    }
    *data = text.into_bytes();
}

/// A new input from `parent`: 1 to 8 stacked mutations (`other` for splicing).
pub fn mutate(parent: &[u8], other: &[u8], rng: &mut Rng) -> Vec<u8> {
    let mut data = parent.to_vec();
    for _ in 0..1 + rng.below(8) {
        mutate_once(&mut data, other, rng);
    }
    data
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mutations_change_inputs_and_stay_in_bounds() {
        let mut rng = Rng::new(7);
        let parent = br#"{"fps": 30, "total_frames": 120, "features": {"action": {"shape": [4]}}}"#.to_vec();
        let mut changed = 0;
        for _ in 0..20_000 {
            let child = mutate(&parent, b"other entry 12345", &mut rng);
            changed += usize::from(child != parent);
            assert!(child.len() < parent.len() + 8 * 8192);
        }
        assert!(changed > 19_000, "{changed} of 20000 changed");
        // Empty inputs grow.
        assert!(!mutate(&[], &[], &mut rng).is_empty());
        // The generator is seeded: the same seed gives the same inputs.
        let (mut a, mut b) = (Rng::new(3), Rng::new(3));
        assert_eq!(mutate(&parent, &[], &mut a), mutate(&parent, &[], &mut b));
    }
}
