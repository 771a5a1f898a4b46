//! The registry of diagnostic codes.
//!
//! Codes are stable: a code is never reused or renumbered. A code that is no
//! longer emitted keeps its row with [`Status::Removed`]. `ARP0xxx` are syntax
//! and file errors, `ARP1xxx` semantic errors, `ARP2xxx` lints (warnings,
//! which a spec can `allow` by name). Every code has a page under
//! `compiler/explain/` that `arpc explain CODE` prints; a test checks that the
//! page's bad example emits its code and its fix does not.

use serde::Serialize;

/// Which family a code belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Group {
    /// `ARP0xxx`: the file cannot be read or parsed.
    Syntax,
    /// `ARP1xxx`: the spec is invalid.
    Semantic,
    /// `ARP2xxx`: probably a mistake; a warning that can be allowed.
    Lint,
}

/// The life-cycle of a code.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    /// Emitted and documented.
    Stable,
    /// No longer emitted; the number stays reserved.
    Removed,
}

/// Everything known about one code.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct CodeInfo {
    /// `ARP1101`
    pub code: &'static str,
    /// `chunk-does-not-divide` (what `allow` takes for lints)
    pub name: &'static str,
    /// Its family.
    pub group: Group,
    /// Its life-cycle state.
    pub status: Status,
    /// One line.
    pub summary: &'static str,
    /// The explain page (markdown).
    #[serde(skip)]
    pub page: &'static str,
}

macro_rules! codes {
    ($( $variant:ident = $code:literal, $name:literal, $group:ident, $summary:literal; )*) => {
        /// A diagnostic code; see [`CODES`] for the table.
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
        pub enum Code {
            $( #[doc = $summary] $variant, )*
        }

        /// Every code, in numeric order.
        pub const CODES: &[CodeInfo] = &[
            $( CodeInfo {
                code: $code,
                name: $name,
                group: Group::$group,
                status: Status::Stable,
                summary: $summary,
                page: include_str!(concat!("../../explain/", $code, ".md")),
            }, )*
        ];

        impl Code {
            /// Every code, in numeric order.
            pub const ALL: &[Code] = &[ $( Code::$variant, )* ];

            /// The registry row of this code.
            pub fn info(self) -> &'static CodeInfo {
                let idx = self as usize;
                match CODES.get(idx) {
                    Some(info) => info,
                    None => &FALLBACK,
                }
            }
        }
    };
}

const FALLBACK: CodeInfo = CodeInfo {
    code: "ARP0000",
    name: "unknown",
    group: Group::Syntax,
    status: Status::Removed,
    summary: "unknown code",
    page: "",
};

codes! {
    SyntaxError = "ARP0001", "syntax-error", Syntax, "the text is not valid .arpseq syntax";
    InvalidNumber = "ARP0002", "invalid-number", Syntax, "a number literal is out of range or not finite";
    IncludeFailed = "ARP0003", "include-failed", Syntax, "an included file cannot be read, or includes itself";
    MisplacedStatement = "ARP0004", "misplaced-statement", Syntax, "a statement appears where it is not allowed, such as outside `spec`";
    MissingSpec = "ARP0005", "missing-spec", Syntax, "the file declares no `spec`, or more than one";
    UnknownKeyword = "ARP1001", "unknown-keyword", Semantic, "a statement starts with a word that is not a keyword here";
    UnknownAttribute = "ARP1002", "unknown-attribute", Semantic, "an attribute is not known for this item";
    DuplicateAttribute = "ARP1003", "duplicate-attribute", Semantic, "an attribute is given twice";
    InvalidValue = "ARP1004", "invalid-value", Semantic, "an attribute's value has the wrong kind or is out of range";
    MissingAttribute = "ARP1005", "missing-attribute", Semantic, "a required attribute or block is missing";
    UnknownName = "ARP1006", "unknown-name", Semantic, "a name refers to nothing declared";
    DuplicateName = "ARP1007", "duplicate-name", Semantic, "a name is declared twice";
    ChunkDoesNotDivide = "ARP1101", "chunk-does-not-divide", Semantic, "a chunk size does not divide its segment's token count";
    ChunkTooLarge = "ARP1102", "chunk-too-large", Semantic, "a chunk is larger than the model's `max_chunk`";
    ExecuteTooLarge = "ARP1103", "execute-too-large", Semantic, "`execute` asks for more tokens than the segment generates";
    TrainOnlyVisible = "ARP1104", "train-only-visible", Semantic, "a generated token would attend to a train-only token that does not exist at inference";
    BranchNotExhaustive = "ARP1105", "branch-not-exhaustive", Semantic, "a branch does not cover every class of its selector";
    BranchSelectorNotDiscrete = "ARP1106", "branch-selector-not-discrete", Semantic, "a branch is selected by a token that is not discrete with named classes";
    PixelMapMismatch = "ARP1107", "pixel-map-mismatch", Semantic, "a heatmap's feature map times its upsampling factor is not the image size";
    HeadKindMismatch = "ARP1108", "head-kind-mismatch", Semantic, "a head does not fit the token's kind";
    SequenceTooLong = "ARP1109", "sequence-too-long", Semantic, "a sequence is longer than the model's `max_seq_len`";
    BlockedUnknownToken = "ARP1110", "blocked-unknown-token", Semantic, "a blocked attention direction names a token that is not in the sequence";
    BindingShapeMismatch = "ARP1111", "binding-shape-mismatch", Semantic, "a data binding's shape does not match the token it feeds";
    GmmZeroComponents = "ARP1112", "gmm-zero-components", Semantic, "a Gaussian-mixture head has no components";
    EmptyBinRange = "ARP1113", "empty-bin-range", Semantic, "bins are declared over an empty range, or fewer than two bins";
    ControlWithHead = "ARP1114", "control-with-head", Semantic, "a control token declares a head, but control tokens are never predicted";
    MissingHead = "ARP1115", "missing-head", Semantic, "a predicted token has no head and its kind has no default";
    EmbedKindMismatch = "ARP1116", "embed-kind-mismatch", Semantic, "an embedding does not fit the token's kind";
    HeadsDoNotDivide = "ARP1117", "heads-do-not-divide", Semantic, "the model width is not a multiple of the number of attention heads";
    MixedControlChunk = "ARP1118", "mixed-control-chunk", Semantic, "a chunk mixes control tokens with predicted tokens";
    ExecuteNotGenerated = "ARP1119", "execute-not-generated", Semantic, "`execute` is set on a segment that is never generated";
    NothingGenerated = "ARP1120", "nothing-generated", Semantic, "the sequence has no token that the model predicts";
    TooManyPaths = "ARP1121", "too-many-paths", Semantic, "branches and stages expand to more sequence layouts than the checker follows";
    HeatmapMapWidth = "ARP1122", "heatmap-map-width", Semantic, "a heatmap head's feature map is not as wide as the model";
    DatasetMismatch = "ARP1123", "dataset-mismatch", Semantic, "the dataset a spec declares does not match the store it is checked against (`arpc check --data`)";
    EmptyLimits = "ARP1124", "empty-limits", Semantic, "a field's `limits` run over an empty range, or are given for a field of classes";
    UnusedToken = "ARP2001", "unused-token", Lint, "a token type is declared but no sequence uses it";
    UnusedObservation = "ARP2002", "unused-observation", Lint, "an observation is declared but nothing reads it";
    UnknownLint = "ARP2003", "unknown-lint", Lint, "`allow` names a lint that does not exist";
    UnusedEncoder = "ARP2004", "unused-encoder", Lint, "an encoder is declared but no layer, head or embedding reads it";
    LimitsNotApplied = "ARP2005", "limits-not-applied", Lint, "a generated token reads a field with `limits` through a derivation that cannot carry them, so it is drawn unbounded";
}

impl Code {
    /// Looks a code up by its number (`ARP1101`, any case) or its name.
    pub fn lookup(text: &str) -> Option<Code> {
        let t = text.trim();
        Code::ALL.iter().copied().find(|c| {
            let i = c.info();
            i.code.eq_ignore_ascii_case(t) || i.name == t
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_is_consistent() {
        assert_eq!(Code::ALL.len(), CODES.len());
        for (i, c) in Code::ALL.iter().enumerate() {
            assert_eq!(*c as usize, i);
            let info = c.info();
            let prefix = match info.group {
                Group::Syntax => "ARP0",
                Group::Semantic => "ARP1",
                Group::Lint => "ARP2",
            };
            assert!(
                info.code.starts_with(prefix),
                "{} is in the wrong group",
                info.code
            );
            assert!(!info.page.is_empty(), "{} has no page", info.code);
        }
        let mut codes: Vec<_> = CODES.iter().map(|c| c.code).collect();
        codes.dedup();
        assert_eq!(codes.len(), CODES.len(), "codes must be unique and sorted");
        assert!(codes.windows(2).all(|w| w[0] < w[1]));
    }
}
