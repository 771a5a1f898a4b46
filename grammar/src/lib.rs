//! The pest grammar of the `.arpseq` language.
//!
//! This crate holds only the grammar (`arpseq.pest`) and the generated
//! parser. The typed syntax tree, all checks and all meaning live in
//! `arpc-compiler`; this crate depends on nothing but pest.

#![allow(missing_docs, reason = "pest_derive generates the Rule enum")]

use pest_derive::Parser;

/// The generated parser; start from [`Rule::file`].
#[derive(Parser)]
#[grammar = "arpseq.pest"]
pub struct ArpseqParser;

/// The name a user should read for a grammar rule in "expected ..." messages.
pub fn rule_display_name(rule: Rule) -> &'static str {
    match rule {
        Rule::EOI => "end of input",
        Rule::file => "a file",
        Rule::stmt => "a statement",
        Rule::keyword => "a keyword",
        Rule::decl => "a `name:` declaration",
        Rule::block => "a `{` block",
        Rule::rbrace => "`}`",
        Rule::term => "a value",
        Rule::pipe_op => "`|>`",
        Rule::call => "a call",
        Rule::call_args => "`(`",
        Rule::arg => "an argument",
        Rule::rparen => "`)`",
        Rule::indexed => "a shaped kind",
        Rule::list => "a `[` list",
        Rule::rbracket => "`]`",
        Rule::range => "a range",
        Rule::number => "a number",
        Rule::string => "a string",
        Rule::string_inner => "string contents",
        Rule::path => "a dotted name",
        Rule::repeat => "a repeat count (`x16`)",
        Rule::arrow => "`->`",
        Rule::ident => "a name",
        Rule::WHITESPACE | Rule::COMMENT | Rule::sep => "whitespace",
        Rule::atom => "a value",
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use pest::Parser;

    fn accepts(src: &str) -> bool {
        ArpseqParser::parse(Rule::file, src).is_ok()
    }

    #[test]
    fn accepts_the_basic_forms() {
        for src in [
            "",
            "// only a comment\n",
            "spec a { }",
            "spec a {\n token t: continuous[2] embed linear head gmm(1)\n}",
            "spec a { sequence { t x4 chunk 2 } }",
            "spec a { model { layers 2; dim 32 } }",
            "spec a { train { optimizer adamw(lr 1e-4, betas [0.95, 0.999]) } }",
            "spec a { token b: bins[1] count 100 range -1..1 }",
            "spec a { sequence { p x4 from data.action |> resample(4)\n |> reverse } }",
            "spec a { sequence { block grip collision -> rot-x } }",
            "include \"common.arpseq\"",
            "spec a { token c: discrete[reach, adjust, screw] }",
        ] {
            assert!(accepts(src), "should accept: {src:?}");
        }
    }

    #[test]
    fn rejects_broken_input() {
        for src in [
            "spec a {",
            "spec a { token t: continuous[2 }",
            "spec a { model { dim 3..} }",
            "spec a { x \"unterminated }",
            "spec a } ",
            "spec a { f(1,, 2) }",
        ] {
            assert!(!accepts(src), "should reject: {src:?}");
        }
    }

    #[test]
    fn repeat_is_not_an_ident_prefix() {
        let pairs = ArpseqParser::parse(Rule::file, "a x16 xy x1y");
        assert!(pairs.is_ok());
        let text = format!("{:?}", pairs.ok());
        assert!(text.contains("repeat"));
    }
}
