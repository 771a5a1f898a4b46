//! Parse, check, lint and format any UTF-8 input, and lower what checks to
//! the IR and render it as `arpc compile --emit` and `arpc masks` print it:
//! none of it may panic, what lowers must pass the IR's validation (the
//! runtime's check of any IR it is given), and formatting what parses must
//! be idempotent.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(src) = std::str::from_utf8(data) {
        let checked = arpc_compiler::check_source("fuzz.arpseq", src);
        if let Some(spec) = &checked.spec {
            if let Ok(ir) = arpc_compiler::ir::lower(spec) {
                assert_eq!(ir.validate(), Ok(()));
                use arpc_compiler::ir::render;
                let _ = (
                    render::layout_text(&ir),
                    render::cost_text(&ir),
                    render::heads_text(&ir),
                    render::schedule_text(&ir),
                );
                for p in &ir.programs {
                    let _ = render::masks_text(p);
                }
            }
        }
        if let Ok(once) = arpc_compiler::fmt::format_source(src) {
            assert_eq!(arpc_compiler::fmt::format_source(&once).ok(), Some(once));
        }
    }
});
