//! Shared by the report tests: headless Chromium loads a report page with a checker injected,
//! which records script errors, console errors and broken images, loads every plot file the
//! page links (`a.plotfile`: the PNG and SVG beside the page) as an image, and writes its
//! verdict into the DOM that `--dump-dom` prints.

#![allow(dead_code)] // each test binary uses its part

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{bail, Context, Result};

/// Chromium waits this much virtual time for the page (images decode, load fires, the plot
/// files load) before it dumps the DOM; virtual time runs as fast as the page lets it.
pub const VIRTUAL_TIME_BUDGET_MS: u32 = 10_000;

/// `PARALLAX_CHROMIUM`, else `chromium` / `chromium-browser` / `google-chrome` on PATH.
pub fn chromium() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("PARALLAX_CHROMIUM") {
        return Some(PathBuf::from(p));
    }
    let path = std::env::var_os("PATH")?;
    for dir in std::env::split_paths(&path) {
        for name in ["chromium", "chromium-browser", "google-chrome"] {
            let p = dir.join(name);
            if p.is_file() {
                return Some(p);
            }
        }
    }
    None
}

/// The checker injected into a copy of the page. After `load` it counts the page's images
/// (broken: not complete or no natural width), then loads every linked plot file as a
/// detached image, and when all have answered writes its verdict into
/// `<pre id="parallax-test">`.
const CHECKER: &str = r#"<script>
(function(){
  var errs = [];
  window.addEventListener('error', function(e){
    var t = e.target;
    if (t && t.tagName === 'IMG') { errs.push('image failed: ' + (t.alt || t.src.slice(0, 40))); }
    else { errs.push('script error: ' + e.message); }
  }, true);
  var ce = console.error;
  console.error = function(){ errs.push('console.error: ' + Array.prototype.join.call(arguments, ' ')); ce.apply(console, arguments); };
  window.addEventListener('load', function(){
    var imgs = document.images, broken = 0;
    for (var i = 0; i < imgs.length; i++) {
      if (!imgs[i].complete || imgs[i].naturalWidth === 0) { broken++; errs.push('broken image: ' + imgs[i].alt); }
    }
    var links = document.querySelectorAll('a.plotfile'), pending = links.length, loaded = 0, failed = [];
    function verdict(){
      var pre = document.createElement('pre');
      pre.id = 'parallax-test';
      pre.textContent = 'IMAGES=' + imgs.length + ' BROKEN=' + broken + ' SVG=' + document.querySelectorAll('svg').length
        + ' PLOTFILES=' + links.length + ' PLOTFILES_LOADED=' + loaded + ' ERRORS=' + errs.length + '\n' + errs.join('\n')
        + (failed.length ? '\nplot files that did not load: ' + failed.join(' ') : '');
      document.body.appendChild(pre);
    }
    if (pending === 0) { verdict(); }
    Array.prototype.forEach.call(links, function(a){
      var im = new Image();
      var answer = function(ok){
        if (ok && im.naturalWidth > 0) { loaded++; } else { failed.push(a.getAttribute('href')); }
        if (--pending === 0) { verdict(); }
      };
      im.onload = function(){ answer(true); };
      im.onerror = function(){ answer(false); };
      im.src = a.href;
    });
  });
})();
</script>"#;

/// A Chromium command with a throwaway profile and everything that would reach the network off.
pub fn chrome_cmd(chrome: &Path, profile: &Path) -> Command {
    let mut c = Command::new(chrome);
    c.args([
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--no-first-run",
        "--disable-extensions",
        "--hide-scrollbars",
        "--enable-logging=stderr",
        "--v=0",
    ])
    .arg(format!("--user-data-dir={}", profile.display()));
    c
}

/// `KEY=<digits>` in the verdict.
pub fn field(dump: &str, key: &str) -> Option<usize> {
    let i = dump.find(&format!("{key}="))? + key.len() + 1;
    dump[i..]
        .chars()
        .take_while(|c| c.is_ascii_digit())
        .collect::<String>()
        .parse()
        .ok()
}

/// What the checker found.
#[derive(Debug)]
pub struct Verdict {
    pub images: Option<usize>,
    pub broken: Option<usize>,
    pub svgs: Option<usize>,
    pub plot_files: Option<usize>,
    pub plot_files_loaded: Option<usize>,
    pub errors: Option<usize>,
    /// The verdict's text (counts, then each error).
    pub text: String,
    /// The page's DOM after the checker ran.
    pub dom: String,
    /// Chromium's console lines that report an error.
    pub console_errors: Vec<String>,
}

/// Loads `page` (an HTML file) in Chromium with the checker injected; the checked copy is
/// written beside `page` (so its relative links resolve the same), the profile under `work`.
pub fn check_page(chrome: &Path, page: &Path, work: &Path) -> Result<Verdict> {
    let html = std::fs::read_to_string(page).with_context(|| page.display().to_string())?;
    let checked = page.with_file_name(format!(
        "{}.checked.html",
        page.file_stem().unwrap_or_default().to_string_lossy()
    ));
    std::fs::write(
        &checked,
        html.replacen("<head>", &format!("<head>{CHECKER}"), 1),
    )?;
    let dump = chrome_cmd(chrome, &work.join("profile"))
        .arg(format!("--virtual-time-budget={VIRTUAL_TIME_BUDGET_MS}"))
        .arg("--dump-dom")
        .arg(format!("file://{}", checked.display()))
        .output()
        .context("running chromium --dump-dom")?;
    let _ = std::fs::remove_file(&checked);
    let dom = String::from_utf8_lossy(&dump.stdout).into_owned();
    let stderr = String::from_utf8_lossy(&dump.stderr);
    let verdict = dom
        .split("<pre id=\"parallax-test\">")
        .nth(1)
        .with_context(|| {
            format!(
                "the checker wrote no verdict on {}; stderr:\n{stderr}",
                page.display()
            )
        })?;
    Ok(Verdict {
        images: field(verdict, "IMAGES"),
        broken: field(verdict, "BROKEN"),
        svgs: field(verdict, "SVG"),
        plot_files: field(verdict, "PLOTFILES"),
        plot_files_loaded: field(verdict, "PLOTFILES_LOADED"),
        errors: field(verdict, "ERRORS"),
        text: verdict
            .split("</pre>")
            .next()
            .unwrap_or_default()
            .to_string(),
        console_errors: stderr
            .lines()
            .filter(|l| l.contains("CONSOLE") && (l.contains("ERROR") || l.contains("Uncaught")))
            .map(str::to_string)
            .collect(),
        dom,
    })
}

/// The HTML of the element `<figure … id="ID">` up to its `</figure>`.
pub fn figure_html<'a>(html: &'a str, id: &str) -> Option<&'a str> {
    let start = html.find(&format!("<figure class=\"fig\" id=\"{id}\""))?;
    let len = html[start..].find("</figure>")?;
    Some(&html[start..start + len])
}

/// A decoded PNG: (width, height, samples, samples per pixel).
pub type Decoded = (u32, u32, Vec<u8>, usize);

/// Every inline PNG (`data:image/png;base64,…`) in `html`, decoded: (width, height, RGB(A)
/// samples, samples per pixel).
pub fn inline_pngs(html: &str) -> Result<Vec<Decoded>> {
    const PREFIX: &str = "data:image/png;base64,";
    let mut out = Vec::new();
    for (i, _) in html.match_indices(PREFIX) {
        let rest = &html[i + PREFIX.len()..];
        let end = rest.find('"').context("unterminated data URI")?;
        let bytes = base64_decode(&rest[..end])?;
        out.push(decode_png(&bytes)?);
    }
    Ok(out)
}

/// Standard base64 (with `=` padding) decoded; the root crate has no base64 dependency and a
/// data URI needs no more than this.
pub fn base64_decode(text: &str) -> Result<Vec<u8>> {
    let value = |c: u8| -> Result<u32> {
        Ok(match c {
            b'A'..=b'Z' => c - b'A',
            b'a'..=b'z' => c - b'a' + 26,
            b'0'..=b'9' => c - b'0' + 52,
            b'+' => 62,
            b'/' => 63,
            _ => bail!("not base64: {:?}", c as char),
        } as u32)
    };
    let t = text.trim_end_matches('=').as_bytes();
    let mut out = Vec::with_capacity(t.len() * 3 / 4);
    for chunk in t.chunks(4) {
        let mut acc = 0u32;
        for (k, &c) in chunk.iter().enumerate() {
            acc |= value(c)? << (18 - 6 * k);
        }
        let bytes = acc.to_be_bytes();
        out.extend_from_slice(&bytes[1..chunk.len()]);
    }
    Ok(out)
}

/// A PNG decoded: (width, height, samples, samples per pixel).
pub fn decode_png(bytes: &[u8]) -> Result<Decoded> {
    let dec = png::Decoder::new(std::io::Cursor::new(bytes));
    let mut r = dec.read_info()?;
    let mut buf = vec![0u8; r.output_buffer_size()];
    let info = r.next_frame(&mut buf)?;
    buf.truncate(info.buffer_size());
    Ok((info.width, info.height, buf, info.color_type.samples()))
}

/// Distinct colours of decoded samples.
pub fn colours(samples: &[u8], ch: usize) -> usize {
    let mut set = std::collections::HashSet::new();
    for px in samples.chunks_exact(ch) {
        set.insert((px[0], px[1 % ch], px[2 % ch]));
    }
    set.len()
}
