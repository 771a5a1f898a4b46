//! `arpc masks --png`: the mask grids of `ir::render::mask_panels` drawn as
//! one image (one panel per inference step, then the training masks), with
//! token names on the rows, chunk ids on the columns and chunk boundaries
//! drawn as lines.

use crate::canvas::Canvas;
use arpc_compiler::ir::Program;
use arpc_compiler::ir::render::{Cell, Panel, mask_panels};

type Rgb = [u8; 3];
const ATTEND: Rgb = [40, 80, 160];
const EMPTY_KEY: Rgb = [230, 140, 30];
const BLOCKED: Rgb = [232, 232, 232];
const BOUNDARY: Rgb = [200, 40, 40];
const LABEL_CHARS: usize = 22;
const MARGIN: usize = 8;

fn color(c: Cell) -> Rgb {
    match c {
        Cell::Blocked => BLOCKED,
        Cell::Attend | Cell::RealKey => ATTEND,
        Cell::EmptyKey => EMPTY_KEY,
    }
}

fn panel_height(panel: &Panel, cell: usize) -> usize {
    if panel.rows.is_empty() {
        14
    } else {
        14 + 10 + panel.rows.len() * cell + MARGIN
    }
}

/// Renders the programs' masks as one PNG image.
pub fn render(programs: &[&Program]) -> Result<Vec<u8>, String> {
    let widest = programs
        .iter()
        .map(|p| p.positions.len())
        .max()
        .unwrap_or(1)
        .max(1);
    let cell = (640 / widest).clamp(3, 12);
    let label_w = LABEL_CHARS * 8 + 4;
    let panels: Vec<(&Program, Vec<Panel>)> =
        programs.iter().map(|p| (*p, mask_panels(p))).collect();
    let legend_h = 16;
    let mut height = MARGIN + legend_h;
    for (_, ps) in &panels {
        height += 14 + ps.iter().map(|p| panel_height(p, cell)).sum::<usize>();
    }
    let longest_title = panels
        .iter()
        .flat_map(|(_, ps)| ps.iter().map(|p| p.title.len()))
        .max()
        .unwrap_or(0);
    let width = (MARGIN * 2 + label_w + widest * cell)
        .max(MARGIN * 2 + longest_title * 8)
        .max(760);
    let mut cv = Canvas::new(width, height + MARGIN);
    // Legend.
    let mut x = MARGIN;
    for (c, name) in [
        (ATTEND, "may attend / real key"),
        (EMPTY_KEY, "empty key, own chunk"),
        (BLOCKED, "blocked"),
        (BOUNDARY, "chunk boundary"),
    ] {
        cv.rect(x, MARGIN, 10, 10, c);
        cv.text(x + 14, MARGIN + 1, name);
        x += 14 + name.len() * 8 + 16;
    }
    let mut y = MARGIN + legend_h;
    for (p, ps) in &panels {
        cv.text(MARGIN, y + 2, &format!("program {}", p.name));
        y += 14;
        for panel in ps {
            cv.text(MARGIN, y + 2, &panel.title);
            y += 14;
            if panel.rows.is_empty() {
                continue;
            }
            let gx = MARGIN + label_w;
            let chunk = |i: usize| p.positions.get(i).map(|q| q.chunk);
            // Column header: chunk id at each chunk start.
            let mut last_x = 0usize;
            for (k, &key) in panel.cols.iter().enumerate() {
                let start = k == 0 || chunk(panel.cols[k - 1]) != chunk(key);
                let cx = gx + k * cell;
                if start && (k == 0 || cx >= last_x + 8 * 3) {
                    cv.text(cx, y, &chunk(key).unwrap_or(0).to_string());
                    last_x = cx;
                }
            }
            y += 10;
            let mut last_label = None;
            for (r, &q) in panel.rows.iter().enumerate() {
                let ry = y + r * cell;
                for k in 0..panel.cols.len() {
                    let inset = usize::from(cell > 4);
                    cv.rect(
                        gx + k * cell,
                        ry,
                        cell - inset,
                        cell - inset,
                        color(panel.cell(r, k)),
                    );
                }
                let starts = r == 0 || chunk(panel.rows[r - 1]) != chunk(q);
                let room = last_label.is_none_or(|ly: usize| ry >= ly + 9);
                if (cell >= 8 || starts) && room {
                    let name = p.positions.get(q).map(|x| x.name.as_str()).unwrap_or("");
                    let mut l = format!("{q:>3} {name}");
                    l.truncate(LABEL_CHARS);
                    cv.text(MARGIN, ry + cell.saturating_sub(8) / 2, &l);
                    last_label = Some(ry);
                }
            }
            // Chunk boundaries.
            let rows_h = panel.rows.len() * cell;
            let cols_w = panel.cols.len() * cell;
            for (k, &key) in panel.cols.iter().enumerate().skip(1) {
                if chunk(panel.cols[k - 1]) != chunk(key) {
                    cv.rect(gx + k * cell - 1, y, 1, rows_h, BOUNDARY);
                }
            }
            for (r, &q) in panel.rows.iter().enumerate().skip(1) {
                if chunk(panel.rows[r - 1]) != chunk(q) {
                    cv.rect(gx, y + r * cell - 1, cols_w, 1, BOUNDARY);
                }
            }
            y += rows_h + MARGIN;
        }
    }
    cv.encode()
}
