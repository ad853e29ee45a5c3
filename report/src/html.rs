//! The HTML page: sections, figures (each with its source files, command and numbers),
//! tables, notes. Everything it shows is inline: CSS in `<style>`, plots as `<svg>`, images as
//! PNG data URIs; no script. Each plot is also kept as a PNG and an SVG file for the folder
//! beside the page ([`PlotFile`]), which the figure links.

use std::fmt::Write as _;
use std::path::Path;

use base64::Engine as _;

/// Escapes text for HTML element content and attribute values.
pub fn esc(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    for ch in s.chars() {
        match ch {
            '&' => o.push_str("&amp;"),
            '<' => o.push_str("&lt;"),
            '>' => o.push_str("&gt;"),
            '"' => o.push_str("&quot;"),
            '\'' => o.push_str("&#39;"),
            c => o.push(c),
        }
    }
    o
}

/// A PNG as a `data:` URI.
pub fn png_data_uri(png: &[u8]) -> String {
    format!(
        "data:image/png;base64,{}",
        base64::engine::general_purpose::STANDARD.encode(png)
    )
}

/// A file of the plots folder beside the page.
#[derive(Clone, Debug)]
pub struct PlotFile {
    /// File name inside the folder (`<figure id>[-k].png|svg`).
    pub name: String,
    pub bytes: Vec<u8>,
}

/// What a figure shows.
pub enum Content {
    /// A plot (from [`crate::plot`]): its SVG inline, its PNG and SVG linked as files.
    Plot(crate::plot::Plot),
    /// PNG bytes, inlined as a data URI; `alt` text.
    Png { png: Vec<u8>, alt: String },
    /// Several of the above side by side, each with a small label.
    Row(Vec<(String, Content)>),
}

/// One figure.
pub struct Figure {
    /// Stable id (`calib-residuals-cam3`); the browser test looks figures up by it.
    pub id: String,
    pub title: String,
    pub content: Content,
    /// What to read in it (one or two sentences).
    pub caption: String,
    /// Files the figure is drawn from, relative to the run folder.
    pub sources: Vec<String>,
    /// The command that wrote those files.
    pub command: String,
    /// The numbers behind it: (name, value).
    pub numbers: Vec<(String, String)>,
}

/// The page being built.
pub struct Page {
    title: String,
    body: String,
    toc: Vec<(String, String)>,
    figures: usize,
    ids: Vec<String>,
    /// URL of the plots folder relative to the page, ending in `/`.
    plots_href: String,
    plot_files: Vec<PlotFile>,
}

/// Slug of `s` for ids: lowercase ASCII alphanumerics and dashes.
pub fn slug(s: &str) -> String {
    let mut o = String::new();
    for c in s.chars() {
        if c.is_ascii_alphanumeric() {
            o.push(c.to_ascii_lowercase());
        } else if !o.ends_with('-') {
            o.push('-');
        }
    }
    o.trim_matches('-').to_string()
}

/// Percent-encodes `s` for a relative URL path (unreserved characters and `/` kept).
pub fn url_path(s: &str) -> String {
    let mut o = String::new();
    for b in s.bytes() {
        if b.is_ascii_alphanumeric() || b"-._~/".contains(&b) {
            o.push(b as char);
        } else {
            o.push_str(&format!("%{b:02X}"));
        }
    }
    o
}

fn count_plots(c: &Content) -> usize {
    match c {
        Content::Plot(_) => 1,
        Content::Png { .. } => 0,
        Content::Row(items) => items.iter().map(|(_, c)| count_plots(c)).sum(),
    }
}

impl Page {
    /// A page on `run_dir` whose plot files will lie in the folder `plots_href` (a URL
    /// relative to the page, e.g. `report-plots/`).
    pub fn new(run_dir: &Path, plots_href: &str) -> Page {
        let mut href = plots_href.to_string();
        if !href.is_empty() && !href.ends_with('/') {
            href.push('/');
        }
        Page {
            title: format!("Parallax report — {}", run_dir.display()),
            body: String::new(),
            toc: Vec::new(),
            figures: 0,
            ids: Vec::new(),
            plots_href: href,
            plot_files: Vec::new(),
        }
    }

    /// Figures added so far.
    pub fn figures(&self) -> usize {
        self.figures
    }

    fn unique_id(&mut self, id: &str) -> String {
        let base = slug(id);
        let mut id = base.clone();
        let mut k = 2;
        while self.ids.contains(&id) {
            id = format!("{base}-{k}");
            k += 1;
        }
        self.ids.push(id.clone());
        id
    }

    /// Opens a stage section (closes the previous one).
    pub fn section(&mut self, title: &str, folder: &str, summary: &str) {
        if !self.toc.is_empty() {
            self.body.push_str("</section>\n");
        }
        let id = self.unique_id(&format!("{title}-{folder}"));
        let _ = write!(
            self.body,
            "<section id=\"{id}\" class=\"stage\"><h2>{} <span class=\"folder\">{}</span></h2>\n<p class=\"summary\">{}</p>\n",
            esc(title),
            esc(folder),
            esc(summary)
        );
        self.toc.push((id, format!("{title} ({folder})")));
    }

    /// A sub-heading inside the section.
    pub fn heading(&mut self, text: &str) {
        let _ = writeln!(self.body, "<h3>{}</h3>", esc(text));
    }

    /// A short paragraph; `warn` draws it as a warning.
    pub fn note(&mut self, text: &str, warn: bool) {
        let _ = writeln!(
            self.body,
            "<p class=\"{}\">{}</p>",
            if warn { "note warn" } else { "note" },
            esc(text)
        );
    }

    /// A table; `id` names it for the tests. Cells are text (escaped).
    pub fn table(&mut self, id: &str, caption: &str, head: &[&str], rows: &[Vec<String>]) {
        let id = self.unique_id(id);
        let _ = write!(
            self.body,
            "<div class=\"tablewrap\"><table id=\"{id}\"><caption>{}</caption><thead><tr>",
            esc(caption)
        );
        for h in head {
            let _ = write!(self.body, "<th>{}</th>", esc(h));
        }
        self.body.push_str("</tr></thead><tbody>");
        for r in rows {
            let class = if r.iter().any(|c| c.starts_with('✗')) {
                " class=\"bad\""
            } else if r.iter().any(|c| c.starts_with('✓') && c.contains("chosen")) {
                " class=\"good\""
            } else {
                ""
            };
            let _ = write!(self.body, "<tr{class}>");
            for c in r {
                let _ = write!(self.body, "<td>{}</td>", esc(c));
            }
            self.body.push_str("</tr>");
        }
        self.body.push_str("</tbody></table></div>\n");
    }

    /// The HTML of `c`; its plots are kept as files named after the figure `fig_id` (`-k`
    /// appended, counting from 1, when the figure holds several).
    fn content_html(&mut self, c: &Content, fig_id: &str, plots: usize, k: &mut usize) -> String {
        match c {
            Content::Plot(p) => {
                *k += 1;
                let name = if plots > 1 {
                    format!("{fig_id}-{k}")
                } else {
                    fig_id.to_string()
                };
                let mut links = String::new();
                for (ext, bytes) in [("png", p.png.clone()), ("svg", p.svg.clone().into_bytes())] {
                    let file = format!("{name}.{ext}");
                    let _ = write!(
                        links,
                        " <a class=\"plotfile\" href=\"{}\" title=\"{}\">{}</a>",
                        esc(&format!("{}{}", self.plots_href, url_path(&file))),
                        esc(&format!("{} ({}×{} px)", p.title, p.size.0, p.size.1)),
                        ext.to_uppercase()
                    );
                    self.plot_files.push(PlotFile { name: file, bytes });
                }
                format!(
                    "<div class=\"plot\">{}<div class=\"plotfiles\">as a file:{links}</div></div>",
                    p.svg
                )
            }
            Content::Png { png, alt } => format!(
                "<img class=\"raster\" src=\"{}\" alt=\"{}\">",
                png_data_uri(png),
                esc(alt)
            ),
            Content::Row(items) => {
                let mut s = String::from("<div class=\"row\">");
                for (label, c) in items {
                    let inner = self.content_html(c, fig_id, plots, k);
                    let _ = write!(
                        s,
                        "<div class=\"cell\">{inner}<div class=\"label\">{}</div></div>",
                        esc(label)
                    );
                }
                s.push_str("</div>");
                s
            }
        }
    }

    /// Adds a figure with its caption, sources, command and numbers.
    pub fn figure(&mut self, f: Figure) {
        self.figures += 1;
        let id = self.unique_id(&f.id);
        let plots = count_plots(&f.content);
        let content = self.content_html(&f.content, &id, plots, &mut 0);
        let _ = write!(
            self.body,
            "<figure class=\"fig\" id=\"{id}\"><figcaption><b>{}</b> {}</figcaption>{content}",
            esc(&f.title),
            esc(&f.caption),
        );
        self.body
            .push_str("<details class=\"behind\" open><summary>command and numbers</summary>");
        let _ = write!(self.body, "<pre class=\"cmd\">$ {}</pre>", esc(&f.command));
        if !f.sources.is_empty() {
            let files: Vec<String> = f
                .sources
                .iter()
                .map(|s| format!("<code>{}</code>", esc(s)))
                .collect();
            let _ = write!(self.body, "<p class=\"src\">from {}</p>", files.join(", "));
        }
        if !f.numbers.is_empty() {
            self.body.push_str("<dl class=\"nums\">");
            for (k, v) in &f.numbers {
                let _ = write!(self.body, "<dt>{}</dt><dd>{}</dd>", esc(k), esc(v));
            }
            self.body.push_str("</dl>");
        }
        self.body.push_str("</details></figure>\n");
    }

    /// The whole document, and the plot files it links.
    pub fn finish(mut self) -> (String, Vec<PlotFile>) {
        if !self.toc.is_empty() {
            self.body.push_str("</section>\n");
        }
        let mut toc = String::from("<nav><ul>");
        for (id, t) in &self.toc {
            let _ = write!(toc, "<li><a href=\"#{id}\">{}</a></li>", esc(t));
        }
        toc.push_str("</ul></nav>");
        let html = format!(
            "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\
             <meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\
             <title>{title}</title><style>{CSS}</style></head>\n<body><header><h1>{title}</h1>\
             <p class=\"gen\">written by <code>parallax report</code>; every figure lists the files and the command behind it.</p>\
             {toc}</header><main>\n{body}</main></body></html>\n",
            title = esc(&self.title),
            body = self.body,
        );
        (html, self.plot_files)
    }
}

const CSS: &str = r#"
:root{--fg:#1d232b;--muted:#5b6673;--line:#d9dee4;--bg:#f5f7f9;--card:#fff;--accent:#1f6feb;--bad:#c62828;--good:#2e7d32}
*{box-sizing:border-box}
body{margin:0;font:14px/1.45 system-ui,-apple-system,"Segoe UI",Roboto,"DejaVu Sans",sans-serif;color:var(--fg);background:var(--bg)}
header{background:#14202e;color:#e8edf3;padding:18px 28px 10px}
header h1{margin:0 0 4px;font-size:20px;font-weight:600}
header .gen{margin:0 0 8px;color:#9fb0c3;font-size:12px}
header code{color:#cfe0f5}
nav ul{list-style:none;margin:0;padding:0;display:flex;flex-wrap:wrap;gap:6px}
nav a{display:inline-block;padding:3px 10px;border-radius:12px;background:#23344a;color:#cfe0f5;text-decoration:none;font-size:12px}
nav a:hover{background:var(--accent);color:#fff}
main{padding:8px 28px 40px;max-width:1500px}
section.stage{margin-top:26px}
h2{font-size:19px;border-bottom:2px solid var(--accent);padding-bottom:4px;margin:0 0 6px}
h2 .folder{font:12px ui-monospace,Menlo,Consolas,monospace;color:var(--muted);font-weight:400;margin-left:8px}
h3{font-size:15px;margin:20px 0 6px;color:#2b3a4b}
.summary{color:var(--muted);margin:2px 0 10px}
.note{margin:6px 0;color:var(--muted)}
.note.warn{color:#8a4b00;background:#fff4e0;border-left:3px solid #f0a020;padding:6px 10px}
figure.fig{display:inline-block;vertical-align:top;background:var(--card);border:1px solid var(--line);border-radius:6px;margin:8px 12px 8px 0;padding:10px 12px;max-width:100%}
figcaption{max-width:760px;margin-bottom:6px;color:#33404e}
figcaption b{color:var(--fg)}
.plot svg{display:block;max-width:100%;height:auto}
.plotfiles{font-size:11px;color:var(--muted);text-align:right;margin-top:1px}
.plotfiles a{color:var(--accent);text-decoration:none;margin-left:4px}
img.raster{display:block;max-width:100%;image-rendering:auto;border:1px solid var(--line)}
.row{display:flex;flex-wrap:wrap;gap:8px}
.row .cell{flex:0 0 auto}
.row .label{font-size:11px;color:var(--muted);text-align:center;margin-top:2px}
details.behind{margin-top:6px;font-size:12px}
details.behind summary{cursor:pointer;color:var(--muted)}
pre.cmd{background:#101820;color:#d6e2ee;padding:6px 9px;border-radius:4px;margin:4px 0;white-space:pre-wrap;word-break:break-all;font:11.5px ui-monospace,Menlo,Consolas,monospace;max-width:760px}
.src{margin:2px 0;color:var(--muted)}
.src code{font-size:11px}
dl.nums{display:grid;grid-template-columns:max-content auto;gap:1px 12px;margin:4px 0 0;max-width:760px}
dl.nums dt{color:var(--muted)}
dl.nums dd{margin:0;font-family:ui-monospace,Menlo,Consolas,monospace;font-size:11.5px}
.tablewrap{overflow-x:auto;margin:8px 0}
table{border-collapse:collapse;background:var(--card);font-size:12px}
caption{text-align:left;color:var(--muted);padding:4px 0}
th,td{border:1px solid var(--line);padding:3px 8px;text-align:left;vertical-align:top}
th{background:#eef2f6;font-weight:600}
td{font-family:ui-monospace,Menlo,Consolas,monospace;font-size:11.5px}
tr.bad td{background:#fdecea}
tr.good td{background:#e8f5e9}
"#;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn escapes_and_builds_one_document() {
        assert_eq!(
            esc("<a href=\"x\">&'"),
            "&lt;a href=&quot;x&quot;&gt;&amp;&#39;"
        );
        assert_eq!(slug("Calibration — cam 3/x"), "calibration-cam-3-x");
        assert_eq!(
            url_path("my report-plots/a b#.png"),
            "my%20report-plots/a%20b%23.png"
        );
        let plot = |t: &str| crate::plot::Plot {
            title: t.into(),
            svg: format!("<svg><text>{t}</text></svg>"),
            png: vec![0x89, b'P'],
            size: (10, 20),
        };
        let mut p = Page::new(Path::new("/run"), &url_path("report plots"));
        p.section("Calibration", "calib", "2 cameras");
        p.figure(Figure {
            id: "fig one".into(),
            title: "T".into(),
            content: Content::Png {
                png: vec![1, 2, 3],
                alt: "a<b".into(),
            },
            caption: "c".into(),
            sources: vec!["calib/x.json".into()],
            command: "parallax calibrate --out calib".into(),
            numbers: vec![("rms".into(), "0.1 px".into())],
        });
        p.figure(Figure {
            id: "fig one".into(),
            title: "T2".into(),
            content: Content::Plot(plot("one")),
            caption: String::new(),
            sources: vec![],
            command: "x".into(),
            numbers: vec![],
        });
        p.figure(Figure {
            id: "two".into(),
            title: "T3".into(),
            content: Content::Row(vec![
                ("a".into(), Content::Plot(plot("a"))),
                ("b".into(), Content::Plot(plot("b"))),
            ]),
            caption: String::new(),
            sources: vec![],
            command: "x".into(),
            numbers: vec![],
        });
        assert_eq!(p.figures(), 3);
        let (html, files) = p.finish();
        // Each plot inline once, and as a PNG and an SVG file named after its figure.
        let names: Vec<&str> = files.iter().map(|f| f.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "fig-one-2.png",
                "fig-one-2.svg",
                "two-1.png",
                "two-1.svg",
                "two-2.png",
                "two-2.svg"
            ]
        );
        assert_eq!(files[0].bytes, vec![0x89, b'P']);
        assert_eq!(files[1].bytes, b"<svg><text>one</text></svg>");
        assert_eq!(html.matches("<svg><text>").count(), 3);
        for n in &names {
            assert!(
                html.contains(&format!("href=\"report%20plots/{n}\"")),
                "no link to {n}"
            );
        }
        assert!(html.contains("id=\"fig-one\"") && html.contains("id=\"fig-one-2\""));
        assert!(html.contains("data:image/png;base64,AQID"));
        assert!(html.contains("alt=\"a&lt;b\""));
        assert_eq!(
            html.matches("<section").count(),
            html.matches("</section>").count()
        );
        assert!(!html.contains("<script"));
    }
}
