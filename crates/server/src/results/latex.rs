//! What LaTeX output shares: escaping, numbers, and the standalone document around a figure or
//! a table.

/// Text set in LaTeX as it reads: `_ % & # $ { } \ ~ ^` escaped.
pub fn escape(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '_' | '%' | '&' | '#' | '$' | '{' | '}' => {
                out.push('\\');
                out.push(c);
            }
            '\\' => out.push_str("\\textbackslash{}"),
            '~' => out.push_str("\\textasciitilde{}"),
            '^' => out.push_str("\\textasciicircum{}"),
            _ => out.push(c),
        }
    }
    out
}

/// A number as pgfplots and CSV readers parse it: plain where that stays short, else with an
/// exponent.
pub fn number(v: f64) -> String {
    if v == 0.0 || (1e-4..1e15).contains(&v.abs()) {
        format!("{v}")
    } else {
        format!("{v:e}")
    }
}

/// A document of its own (`\documentclass{standalone}`), so that it compiles with pdflatex as
/// it is and drops into a paper through the standalone package.
pub fn standalone(packages: &[&str], preamble: &str, body: &str) -> String {
    let mut doc = String::from("\\documentclass{standalone}\n");
    for p in packages {
        doc.push_str(&format!("\\usepackage{{{p}}}\n"));
    }
    doc.push_str(preamble);
    doc.push_str("\\begin{document}\n");
    doc.push_str(body);
    doc.push_str("\\end{document}\n");
    doc
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn special_characters_are_escaped() {
        assert_eq!(
            escape("cost_limit=5% & #2 {$x$} a\\b ~^"),
            "cost\\_limit=5\\% \\& \\#2 \\{\\$x\\$\\} a\\textbackslash{}b \\textasciitilde{}\\textasciicircum{}"
        );
        assert_eq!(escape("plain text 1.5"), "plain text 1.5");
    }

    #[test]
    fn numbers_stay_short_and_parse_back() {
        for (v, text) in [
            (0.0, "0"),
            (1.5, "1.5"),
            (-250.0, "-250"),
            (1e-7, "1e-7"),
            (3e20, "3e20"),
        ] {
            assert_eq!(number(v), text);
            assert_eq!(text.parse::<f64>(), Ok(v));
        }
    }
}
