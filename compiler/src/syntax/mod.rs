//! Syntax: the span-carrying syntax tree ([`ast`]) and the pest front end
//! ([`parse`]). Nothing here knows what a keyword means.

pub mod ast;
pub mod parse;
