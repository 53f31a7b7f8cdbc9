//! The stand-in language stream until the frozen CLIP text encoder lands: every instruction gets
//! a fixed N(0, 1) embedding drawn from a generator seeded by a hash of its text, so training,
//! evaluation and the policy server agree on it without any shared table.

use rand::rngs::StdRng;
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};

/// FNV-1a (64-bit) of the instruction with surrounding white space removed and lower-cased.
fn text_hash(text: &str) -> u64 {
    crate::files::fnv1a(crate::files::FNV1A_START, text.trim().to_lowercase().as_bytes())
}

/// The `d_lang` embedding of an instruction: deterministic in the text, N(0, 1) entries.
pub fn hashed_text_embedding(text: &str, d_lang: usize) -> Vec<f32> {
    let mut rng = StdRng::seed_from_u64(text_hash(text));
    (0..d_lang).map(|_| StandardNormal.sample(&mut rng)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embeddings_are_fixed_per_text_and_differ_between_texts() {
        let a = hashed_text_embedding("pick up the cube", 16);
        assert_eq!(a, hashed_text_embedding("  Pick up the cube ", 16));
        let b = hashed_text_embedding("open the drawer", 16);
        assert_ne!(a, b);
        assert!(a.iter().all(|v| v.is_finite()) && a.iter().any(|v| v.abs() > 0.1));
        // Known value: the hash is part of the checkpoint's contract with the server.
        assert_eq!(text_hash(""), 0xcbf2_9ce4_8422_2325);
    }
}
