//! The tokenizer, identical to `export/data.py`: ASCII-lowercase, tokens are the maximal runs of
//! `[a-z0-9]`, everything else separates; unknown words map to the unknown id.

use std::collections::HashMap;
use std::path::Path;

use serde::Deserialize;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TokenError {
    #[error("the instruction is empty (it has no words)")]
    Empty,
    #[error("the instruction has {got} words; this model reads at most {max}")]
    TooLong { got: usize, max: usize },
    #[error("the instruction contains a control character at byte {0}; send plain text")]
    Control(usize),
}

#[derive(Deserialize)]
struct VocabFile {
    pad: u32,
    unk: u32,
    words: Vec<String>,
}

/// Word ids of one model, loaded from its `vocab.json`.
pub struct Vocab {
    ids: HashMap<String, u32>,
    pub pad: u32,
    pub unk: u32,
    pub words: Vec<String>,
}

impl Vocab {
    pub fn load(path: &Path) -> anyhow::Result<Vocab> {
        let text = std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("cannot read {}: {e}", path.display()))?;
        let file: VocabFile = serde_json::from_str(&text).map_err(|e| anyhow::anyhow!("{}: not a vocabulary file: {e}", path.display()))?;
        let ids: HashMap<String, u32> = file.words.iter().enumerate().map(|(i, w)| (w.clone(), i as u32)).collect();
        if ids.len() != file.words.len() {
            anyhow::bail!("{}: field words: a word appears twice", path.display());
        }
        for (name, id) in [("pad", file.pad), ("unk", file.unk)] {
            if id as usize >= file.words.len() {
                anyhow::bail!("{}: field {name}: id {id} is outside the {} words", path.display(), file.words.len());
            }
        }
        Ok(Vocab { ids, pad: file.pad, unk: file.unk, words: file.words })
    }

    pub fn id(&self, word: &str) -> u32 {
        self.ids.get(word).copied().unwrap_or(self.unk)
    }

    /// Writes the ids of `text` into `out` (padded with the pad id) and returns the number of
    /// real tokens. Refuses empty and oversized instructions rather than truncating them.
    /// Allocates nothing: words are looked up through a fixed stack buffer.
    pub fn encode_into(&self, text: &str, out: &mut [i64]) -> Result<usize, TokenError> {
        if let Some(i) = text.bytes().position(|b| b.is_ascii_control() && !b.is_ascii_whitespace()) {
            return Err(TokenError::Control(i));
        }
        let max = out.len();
        let mut n = 0;
        let mut word = [0u8; 64];
        for tok in words(text) {
            if n < max {
                let id = if tok.len() <= word.len() {
                    let w = &mut word[..tok.len()];
                    w.copy_from_slice(tok.as_bytes());
                    w.make_ascii_lowercase();
                    self.id(std::str::from_utf8(w).expect("ASCII"))
                } else {
                    self.unk
                };
                out[n] = id as i64;
            }
            n += 1;
        }
        if n == 0 {
            return Err(TokenError::Empty);
        }
        if n > max {
            return Err(TokenError::TooLong { got: n, max });
        }
        out[n..].fill(self.pad as i64);
        Ok(n)
    }
}

/// The token strings of `text` (before lower-casing): maximal runs of ASCII letters and digits.
pub fn words(text: &str) -> impl Iterator<Item = &str> {
    text.split(|c: char| !c.is_ascii_alphanumeric()).filter(|w| !w.is_empty())
}

/// Lower-cased tokens, as the Python tokenizer returns them.
pub fn tokenize(text: &str) -> Vec<String> {
    words(text).map(|w| w.to_ascii_lowercase()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The README's rule: the control characters are the ASCII ones (0x00-0x1F, 0x7F) except tab,
    /// line feed, form feed and carriage return; characters beyond ASCII (C1 controls such as
    /// U+0085) are not checked.
    #[test]
    fn control_characters_are_exactly_the_documented_ones() {
        let v = Vocab { ids: HashMap::new(), pad: 0, unk: 1, words: vec!["<pad>".into(), "<unk>".into()] };
        let mut out = [0i64; 8];
        for b in 0u8..=0x7F {
            let text = format!("go{}forward", b as char);
            let refused = matches!(v.encode_into(&text, &mut out), Err(TokenError::Control(2)));
            let documented = (b < 0x20 && ![0x09, 0x0A, 0x0C, 0x0D].contains(&b)) || b == 0x7F;
            assert_eq!(refused, documented, "byte {b:#04x}");
        }
        assert!(v.encode_into("go\u{85}forward", &mut out).is_ok());
    }
}
