//! 3ds Max ASCII Export (`.ase`) import: the generic head template's source format.
//!
//! Four stages, each in its own section below:
//! 1. **decoding** — UTF-8 (with or without BOM) or UTF-16 LE/BE with BOM, to text;
//! 2. **tokenising** — `*KEYWORD`, `{`, `}`, `"string"`, bare words, `:` and `,`, each
//!    with its 1-based line; line breaks are whitespace, so CRLF and CR files read the
//!    same as LF ones;
//! 3. **parsing** — a recursive-descent reader of the blocks facefit needs
//!    (`*MATERIAL_LIST`, `*GEOMOBJECT` → `*NODE_TM`, `*MESH`), whose recursion depth is
//!    fixed by the grammar; every other block (animation, cameras, lights, helpers,
//!    shapes, extra mapping channels, vertex colours, unknown keywords) is skipped by an
//!    iterative brace counter, so hostile nesting cannot overflow the stack;
//! 4. **assembly** into one [`Mesh`] in facefit's frame.
//!
//! Grammar, semantics and the pitfalls handled here are in `docs/SPEC.md` §1.
//! Normals are recomputed by [`Mesh::recompute_normals`] (O(n log n) on any input; see
//! there for how hostile overlapping smoothing groups are bounded).
//!
//! Frames and units: the file's vertices are already in 3ds Max world space (Z-up,
//! right-handed, the scene's units); they are rotated to Y-up by
//! (x, y, z) ↦ (x, z, −y) (det +1, so windings are kept) and keep their units. UVs are
//! stored in the glTF convention, v' = 1 − v. Normals are always recomputed from the
//! positions per smoothing group; the file's own normals are kept only as metadata.
//!
//! Robustness: every declared count is checked against [`ImportLimits`] *and* against
//! what the rest of the input could hold before anything is reserved for it; elements
//! are stored by their written index and every index is range-checked; no input makes
//! this module panic.

use std::borrow::Cow;
use std::collections::HashMap;
use std::collections::hash_map::Entry as MapEntry;
use std::fmt;
use std::ops::Range;

use nalgebra::{Matrix4, Point3, Vector3};

use crate::error::{ImportError, ImportErrorKind, ImportLimits, Location};
use crate::mesh::{Imported, Material, Mesh, Part, SourceObject, UvTransform};

const FORMAT: &str = "ASE";

/// Imports an ASE file as one mesh with a part per (object, material).
///
/// Positions are in Y-up world space, in the file's units, in written-index order, all
/// `*GEOMOBJECT`s concatenated in file order; normals are recomputed per smoothing
/// group. Every error names its line ([`Location::Line`]) except whole-input problems
/// (size, empty result), which use [`Location::File`].
pub fn import_ase(bytes: &[u8], limits: &ImportLimits) -> Result<Imported, ImportError> {
    parse_ase(bytes, limits).map(|scene| scene.imported)
}

/// Like [`import_ase`], and also returns per-object metadata (`*NODE_TM`, parent, the
/// file's normals, which positions and parts belong to which object).
pub fn parse_ase(bytes: &[u8], limits: &ImportLimits) -> Result<AseScene, ImportError> {
    let size = u64::try_from(bytes.len()).unwrap_or(u64::MAX);
    if size > limits.max_bytes {
        return Err(ImportError::new(
            FORMAT,
            Location::File,
            ImportErrorKind::TooLarge {
                what: "input size in bytes",
                value: size,
                limit: limits.max_bytes,
            },
        ));
    }
    let text = decode(bytes)?;
    let mut parser = Parser::new(&text, limits);
    let file = parser.file()?;
    assemble(file, parser.warnings)
}

/// An imported ASE scene: the mesh, plus what facefit keeps about each object.
#[derive(Debug, Clone, PartialEq)]
pub struct AseScene {
    pub imported: Imported,
    /// One entry per `*GEOMOBJECT` with a `*MESH`, parallel to `imported.objects`.
    pub objects: Vec<AseObject>,
}

/// Metadata of one `*GEOMOBJECT`.
#[derive(Debug, Clone, PartialEq)]
pub struct AseObject {
    /// `*NODE_NAME`.
    pub name: String,
    /// `*NODE_PARENT`, if any.
    pub parent: Option<String>,
    /// The object's `*NODE_TM`, if written. Metadata only: the vertices are already in
    /// world space.
    pub node_tm: Option<NodeTm>,
    /// This object's positions within `imported.mesh.positions`.
    pub positions: Range<usize>,
    /// This object's parts within `imported.mesh.parts` (one per material it uses).
    pub parts: Range<usize>,
    /// The file's `*MESH_VERTEXNORMAL`s, per face (written index) and corner, rotated to
    /// Y-up but in the object's frame: the exporter does not apply `NODE_TM` to normals.
    /// A corner the file gives no vertex normal for gets its `*MESH_FACENORMAL` (zero if
    /// that is missing too; both cases are warned about). `None` without
    /// `*MESH_NORMALS`.
    pub file_normals: Option<Vec<[Vector3<f32>; 3]>>,
}

/// A `*NODE_TM` as written: 3ds Max Z-up world, row-vector convention,
/// `p_world = p_local · [ROW0; ROW1; ROW2] + ROW3`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NodeTm {
    /// `*TM_ROW0` … `*TM_ROW3`; rows not written stay those of the identity.
    pub rows: [[f64; 3]; 4],
}

impl NodeTm {
    /// The column-vector matrix taking points of the object's local 3ds Max frame to
    /// facefit's Y-up world: the axis rotation of [`to_y_up`] after the node transform.
    pub fn world_from_local(&self) -> Matrix4<f64> {
        let [r0, r1, r2, r3] = self.rows;
        // Column k of the 3×3 is ROWk, because the file multiplies row vectors.
        let max_world = Matrix4::new(
            r0[0], r1[0], r2[0], r3[0], //
            r0[1], r1[1], r2[1], r3[1], //
            r0[2], r1[2], r2[2], r3[2], //
            0.0, 0.0, 0.0, 1.0,
        );
        let y_up = Matrix4::new(
            1.0, 0.0, 0.0, 0.0, //
            0.0, 0.0, 1.0, 0.0, //
            0.0, -1.0, 0.0, 0.0, //
            0.0, 0.0, 0.0, 1.0,
        );
        y_up * max_world
    }

    /// The object's pivot (`*TM_ROW3`) in facefit's Y-up world.
    pub fn pivot(&self) -> Point3<f64> {
        Point3::from(to_y_up(self.rows[3]))
    }
}

impl Default for NodeTm {
    fn default() -> Self {
        Self {
            rows: [
                [1.0, 0.0, 0.0],
                [0.0, 1.0, 0.0],
                [0.0, 0.0, 1.0],
                [0.0, 0.0, 0.0],
            ],
        }
    }
}

/// 3ds Max Z-up to facefit Y-up: (x, y, z) ↦ (x, z, −y). A rotation (det +1), so
/// triangle windings are kept as written.
pub fn to_y_up([x, y, z]: [f64; 3]) -> [f64; 3] {
    [x, z, -y]
}

// ---------------------------------------------------------------------------------------
// Errors and warnings
// ---------------------------------------------------------------------------------------

fn error_at(line: usize, kind: ImportErrorKind) -> ImportError {
    ImportError::new(FORMAT, Location::Line(line), kind)
}

fn syntax(line: usize, message: impl Into<String>) -> ImportError {
    error_at(line, ImportErrorKind::Syntax(message.into()))
}

/// Most warnings kept; a hostile file could otherwise produce one per line.
const MAX_WARNINGS: usize = 100;

/// Recoverable oddities, each prefixed with its line, capped at [`MAX_WARNINGS`].
#[derive(Debug, Default)]
struct Warnings(Vec<String>);

impl Warnings {
    fn push(&mut self, line: usize, message: impl fmt::Display) {
        match self.0.len() {
            n if n < MAX_WARNINGS => self.0.push(format!("line {line}: {message}")),
            MAX_WARNINGS => self.0.push("further warnings suppressed".to_string()),
            _ => {}
        }
    }
}

// ---------------------------------------------------------------------------------------
// Decoding
// ---------------------------------------------------------------------------------------

/// Decodes the input by its byte-order mark: UTF-8 (BOM optional), UTF-16 LE or BE.
fn decode(bytes: &[u8]) -> Result<Cow<'_, str>, ImportError> {
    if let Some(rest) = bytes.strip_prefix(b"\xEF\xBB\xBF") {
        decode_utf8(rest)
    } else if let Some(rest) = bytes.strip_prefix(b"\xFF\xFE") {
        decode_utf16(rest, u16::from_le_bytes)
    } else if let Some(rest) = bytes.strip_prefix(b"\xFE\xFF") {
        decode_utf16(rest, u16::from_be_bytes)
    } else {
        decode_utf8(bytes)
    }
}

fn not_utf8(line: usize) -> ImportError {
    error_at(line, ImportErrorKind::NotUtf8)
}

fn decode_utf8(bytes: &[u8]) -> Result<Cow<'_, str>, ImportError> {
    std::str::from_utf8(bytes).map(Cow::Borrowed).map_err(|e| {
        let valid = bytes.get(..e.valid_up_to()).unwrap_or_default();
        not_utf8(1 + valid.iter().filter(|&&b| b == b'\n').count())
    })
}

fn decode_utf16(bytes: &[u8], unit: fn([u8; 2]) -> u16) -> Result<Cow<'_, str>, ImportError> {
    let pairs = bytes.chunks_exact(2);
    let odd_byte = !pairs.remainder().is_empty();
    let units = pairs.map(|pair| unit([pair[0], pair[1]]));
    let mut text = String::with_capacity(bytes.len() / 2);
    let mut line = 1;
    for c in char::decode_utf16(units) {
        let c = c.map_err(|_| not_utf8(line))?;
        if c == '\n' {
            line += 1;
        }
        text.push(c);
    }
    if odd_byte {
        return Err(not_utf8(line));
    }
    Ok(Cow::Owned(text))
}

// ---------------------------------------------------------------------------------------
// Tokenising
// ---------------------------------------------------------------------------------------

#[derive(Debug, Clone, Copy, PartialEq)]
enum Tok<'a> {
    /// `*NAME`, star included.
    Keyword(&'a str),
    Open,
    Close,
    /// The text between double quotes (strings do not span lines).
    Str(&'a str),
    /// Anything else between delimiters: numbers, bare identifiers, face labels.
    Word(&'a str),
    /// `:` is a token of its own, so `0:`, `A:0` and `A: 0` all read alike.
    Colon,
    /// `,` separates smoothing groups.
    Comma,
    End,
}

impl fmt::Display for Tok<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        // Bound what a hostile file can put into an error message.
        let clip = |s: &str| s.chars().take(40).collect::<String>();
        match self {
            Tok::Keyword(k) => write!(f, "{}", clip(k)),
            Tok::Open => f.write_str("'{'"),
            Tok::Close => f.write_str("'}'"),
            Tok::Str(s) => write!(f, "\"{}\"", clip(s)),
            Tok::Word(w) => write!(f, "'{}'", clip(w)),
            Tok::Colon => f.write_str("':'"),
            Tok::Comma => f.write_str("','"),
            Tok::End => f.write_str("end of input"),
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct Token<'a> {
    tok: Tok<'a>,
    /// 1-based line the token starts on.
    line: usize,
}

/// Splits the text into tokens on demand, with one token of look-ahead.
struct Lexer<'a> {
    src: &'a str,
    pos: usize,
    /// Line at `pos`.
    line: usize,
    /// Line of the last token before the end, where the end is reported.
    last_line: usize,
    peeked: Option<Token<'a>>,
}

fn is_delimiter(b: u8) -> bool {
    b <= b' ' || matches!(b, b'{' | b'}' | b'"' | b':' | b',')
}

impl<'a> Lexer<'a> {
    fn new(src: &'a str) -> Self {
        Self {
            src,
            pos: 0,
            line: 1,
            last_line: 1,
            peeked: None,
        }
    }

    fn peek(&mut self) -> Result<Token<'a>, ImportError> {
        if let Some(token) = self.peeked {
            return Ok(token);
        }
        let token = self.scan()?;
        self.peeked = Some(token);
        Ok(token)
    }

    fn next(&mut self) -> Result<Token<'a>, ImportError> {
        match self.peeked.take() {
            Some(token) => Ok(token),
            None => self.scan(),
        }
    }

    /// Bytes of text not yet tokenised (a peeked token counts as consumed).
    fn remaining(&self) -> usize {
        self.src.len().saturating_sub(self.pos)
    }

    /// Line of the last token before the end of the input.
    fn last_line(&self) -> usize {
        self.last_line
    }

    fn scan(&mut self) -> Result<Token<'a>, ImportError> {
        let bytes = self.src.as_bytes();
        while let Some(&b) = bytes.get(self.pos) {
            if b > b' ' {
                break;
            }
            // CRLF is one line break; a lone CR (classic Mac) is one too.
            if b == b'\n' || (b == b'\r' && bytes.get(self.pos + 1) != Some(&b'\n')) {
                self.line += 1;
            }
            self.pos += 1;
        }
        let start = self.pos;
        let Some(&first) = bytes.get(start) else {
            return Ok(Token {
                tok: Tok::End,
                line: self.last_line,
            });
        };
        let line = self.line;
        self.last_line = line;
        let single = |tok| (tok, start + 1);
        let (tok, end) = match first {
            b'{' => single(Tok::Open),
            b'}' => single(Tok::Close),
            b':' => single(Tok::Colon),
            b',' => single(Tok::Comma),
            b'"' => {
                let body = start + 1;
                let rest = bytes.get(body..).unwrap_or_default();
                let len = rest
                    .iter()
                    .position(|&b| matches!(b, b'"' | b'\n' | b'\r'))
                    .filter(|&len| rest.get(len) == Some(&b'"'))
                    .ok_or_else(|| syntax(line, "unterminated string"))?;
                (Tok::Str(self.text(body, body + len)), body + len + 1)
            }
            _ => {
                let rest = bytes.get(start..).unwrap_or_default();
                let len = rest
                    .iter()
                    .position(|&b| is_delimiter(b))
                    .unwrap_or(rest.len());
                let text = self.text(start, start + len);
                let tok = if first == b'*' {
                    Tok::Keyword(text)
                } else {
                    Tok::Word(text)
                };
                (tok, start + len)
            }
        };
        self.pos = end;
        Ok(Token { tok, line })
    }

    /// `src[start..end]`; the bounds always sit next to ASCII delimiters, so they are
    /// character boundaries.
    fn text(&self, start: usize, end: usize) -> &'a str {
        self.src.get(start..end).unwrap_or_default()
    }
}

// ---------------------------------------------------------------------------------------
// Parsing: blocks, arguments, counted lists
// ---------------------------------------------------------------------------------------

/// An open `{ … }`: the keyword that opened it and its line, for truncation messages.
#[derive(Debug, Clone, Copy)]
struct Block<'a> {
    what: &'a str,
    line: usize,
}

/// Which limit a declared count is held to.
#[derive(Debug, Clone, Copy)]
enum Budget {
    /// Positions in the whole file: `max_vertices`.
    Positions,
    /// Faces in the whole file: `max_triangles`.
    Faces,
    /// Texture vertices of one object: `max_vertices`.
    TexVertices,
    /// Texture faces of one object: `max_triangles`.
    TexFaces,
    /// Materials or sub-materials of one list: [`MAX_MATERIALS`].
    Materials,
}

/// Most materials (or sub-materials of one material) accepted.
const MAX_MATERIALS: u64 = 65_536;

/// A list element kind with a declared count: the keywords, the wording of errors, the
/// least text one element takes and the limit the count is held to.
#[derive(Debug)]
struct Counted {
    /// The count keyword, e.g. `*MESH_NUMVERTEX`.
    count: &'static str,
    /// The element keyword, e.g. `*MESH_VERTEX`.
    element: &'static str,
    /// What an index counts, for errors: "vertex index 9 is out of range (count 8)".
    noun: &'static str,
    /// The shortest text of one element, e.g. `*MESH_VERTEX 0 0 0 0` (20 bytes).
    min_bytes: u64,
    /// Error wording when a count exceeds what the rest of the input could hold.
    beyond_input: &'static str,
    budget: Budget,
}

const VERTICES: Counted = Counted {
    count: "*MESH_NUMVERTEX",
    element: "*MESH_VERTEX",
    noun: "vertex",
    min_bytes: 20,
    beyond_input: "*MESH_NUMVERTEX (limited by the bytes left in the file)",
    budget: Budget::Positions,
};
const FACES: Counted = Counted {
    count: "*MESH_NUMFACES",
    element: "*MESH_FACE",
    noun: "face",
    // `*MESH_FACE 0 A:0 B:0 C:0`
    min_bytes: 24,
    beyond_input: "*MESH_NUMFACES (limited by the bytes left in the file)",
    budget: Budget::Faces,
};
const TEX_VERTICES: Counted = Counted {
    count: "*MESH_NUMTVERTEX",
    element: "*MESH_TVERT",
    noun: "texture vertex",
    // `*MESH_TVERT 0 0 0` (w is optional)
    min_bytes: 17,
    beyond_input: "*MESH_NUMTVERTEX (limited by the bytes left in the file)",
    budget: Budget::TexVertices,
};
const TEX_FACES: Counted = Counted {
    count: "*MESH_NUMTVFACES",
    element: "*MESH_TFACE",
    noun: "texture face",
    min_bytes: 19,
    beyond_input: "*MESH_NUMTVFACES (limited by the bytes left in the file)",
    budget: Budget::TexFaces,
};
const MATERIALS: Counted = Counted {
    count: "*MATERIAL_COUNT",
    element: "*MATERIAL",
    noun: "material",
    // `*MATERIAL 0{}`
    min_bytes: 13,
    beyond_input: "*MATERIAL_COUNT (limited by the bytes left in the file)",
    budget: Budget::Materials,
};
const SUB_MATERIALS: Counted = Counted {
    count: "*NUMSUBMTLS",
    element: "*SUBMATERIAL",
    noun: "sub-material",
    min_bytes: 16,
    beyond_input: "*NUMSUBMTLS (limited by the bytes left in the file)",
    budget: Budget::Materials,
};

/// One element as read: its written index, its line and its value.
#[derive(Debug)]
struct Entry<T> {
    index: i64,
    line: usize,
    value: T,
}

/// Elements of one kind in reading order, with their declared count, until
/// [`Parser::resolve`] puts them in written-index order.
#[derive(Debug)]
struct List<T> {
    counted: &'static Counted,
    /// Declared count and its line.
    declared: Option<(usize, usize)>,
    /// Line of the list's `{ … }` block, once read.
    opened: Option<usize>,
    entries: Vec<Entry<T>>,
}

impl<T> List<T> {
    fn new(counted: &'static Counted) -> Self {
        Self {
            counted,
            declared: None,
            opened: None,
            entries: Vec::new(),
        }
    }

    /// Whether the file declared or listed any element.
    fn is_present(&self) -> bool {
        self.opened.is_some() || self.declared.is_some_and(|(count, _)| count > 0)
    }
}

struct Parser<'a, 'l> {
    lex: Lexer<'a>,
    limits: &'l ImportLimits,
    /// Number of `{` currently open.
    depth: usize,
    positions_used: u64,
    faces_used: u64,
    warnings: Warnings,
}

impl<'a, 'l> Parser<'a, 'l> {
    fn new(src: &'a str, limits: &'l ImportLimits) -> Self {
        Self {
            lex: Lexer::new(src),
            limits,
            depth: 0,
            positions_used: 0,
            faces_used: 0,
            warnings: Warnings::default(),
        }
    }

    // --- blocks -------------------------------------------------------------------------

    /// Accounts for a `{` just read at `line`.
    fn enter(&mut self, line: usize) -> Result<(), ImportError> {
        self.depth += 1;
        if self.depth > self.limits.max_depth {
            return Err(error_at(
                line,
                ImportErrorKind::TooLarge {
                    what: "block nesting depth",
                    value: self.depth as u64,
                    limit: self.limits.max_depth as u64,
                },
            ));
        }
        Ok(())
    }

    fn truncated(&self, block: &Block<'_>) -> ImportError {
        error_at(
            self.lex.last_line(),
            ImportErrorKind::Truncated {
                expected: Some(format!(
                    "'}}' closing {} from line {}",
                    block.what, block.line
                )),
            },
        )
    }

    /// Skips the rest of the keyword's arguments and opens its `{ … }` block.
    fn open(&mut self, what: &'a str, line: usize) -> Result<Block<'a>, ImportError> {
        while self.arg()?.is_some() {}
        let token = self.lex.next()?;
        match token.tok {
            Tok::Open => {
                self.enter(token.line)?;
                Ok(Block { what, line })
            }
            Tok::End => Err(error_at(
                token.line,
                ImportErrorKind::Truncated {
                    expected: Some(format!("'{{' after {what}")),
                },
            )),
            found => Err(syntax(
                token.line,
                format!("expected '{{' after {what} (line {line}), found {found}"),
            )),
        }
    }

    /// Skips the body of a block whose `{` was just read and entered, iteratively.
    fn skip_body(&mut self, block: Block<'a>) -> Result<(), ImportError> {
        let outer = self.depth.saturating_sub(1);
        while self.depth > outer {
            let token = self.lex.next()?;
            match token.tok {
                Tok::Open => self.enter(token.line)?,
                Tok::Close => self.depth -= 1,
                Tok::End => return Err(self.truncated(&block)),
                _ => {}
            }
        }
        Ok(())
    }

    /// The next keyword directly inside `block` (`None` = file level) with its line, or
    /// `None` at the block's `}` (or at the end of the file, for file level).
    ///
    /// Arguments the caller left unread and nested blocks of keywords it does not know
    /// are skipped here: that is how unknown keywords, extra values and whole unwanted
    /// sections (`*MESH_ANIMATION`, `*TM_ANIMATION`, …) are passed over.
    fn next_keyword(
        &mut self,
        block: Option<&Block<'a>>,
    ) -> Result<Option<(&'a str, usize)>, ImportError> {
        loop {
            let token = self.lex.next()?;
            match (token.tok, block) {
                (Tok::Keyword(keyword), _) => return Ok(Some((keyword, token.line))),
                (Tok::Open, _) => {
                    self.enter(token.line)?;
                    self.skip_body(Block {
                        what: "'{'",
                        line: token.line,
                    })?;
                }
                (Tok::Close, Some(_)) => {
                    self.depth = self.depth.saturating_sub(1);
                    return Ok(None);
                }
                (Tok::Close, None) => {
                    return Err(syntax(token.line, "'}' without a matching '{'"));
                }
                (Tok::End, Some(block)) => return Err(self.truncated(block)),
                (Tok::End, None) => return Ok(None),
                (Tok::Str(_) | Tok::Word(_) | Tok::Colon | Tok::Comma, _) => {}
            }
        }
    }

    // --- arguments ----------------------------------------------------------------------

    /// The next token if it is an argument (not a keyword, brace or the end).
    fn arg(&mut self) -> Result<Option<Token<'a>>, ImportError> {
        let token = self.lex.peek()?;
        match token.tok {
            Tok::Word(_) | Tok::Str(_) | Tok::Colon | Tok::Comma => {
                self.lex.next()?;
                Ok(Some(token))
            }
            _ => Ok(None),
        }
    }

    fn unexpected(&self, token: Token<'_>, what: &str) -> ImportError {
        match token.tok {
            Tok::End => error_at(
                token.line,
                ImportErrorKind::Truncated {
                    expected: Some(what.to_string()),
                },
            ),
            found => syntax(token.line, format!("expected {what}, found {found}")),
        }
    }

    /// A bare word argument (a number).
    fn word(&mut self, what: &str) -> Result<(&'a str, usize), ImportError> {
        let token = self.lex.peek()?;
        match token.tok {
            Tok::Word(word) => {
                self.lex.next()?;
                Ok((word, token.line))
            }
            _ => Err(self.unexpected(token, what)),
        }
    }

    /// An integer; range checks are the caller's (indices keep their sign for errors).
    fn integer(&mut self, what: &str) -> Result<i64, ImportError> {
        let (word, line) = self.word(what)?;
        word.parse()
            .map_err(|_| syntax(line, format!("expected {what}, found {}", Tok::Word(word))))
    }

    fn unsigned(&mut self, what: &str) -> Result<u64, ImportError> {
        let (word, line) = self.word(what)?;
        word.parse().map_err(|_| {
            syntax(
                line,
                format!(
                    "expected {what} (an integer ≥ 0), found {}",
                    Tok::Word(word)
                ),
            )
        })
    }

    /// A finite number.
    fn number(&mut self, what: &'static str) -> Result<f64, ImportError> {
        let (word, line) = self.word(what)?;
        let value: f64 = word
            .parse()
            .map_err(|_| syntax(line, format!("expected {what}, found {}", Tok::Word(word))))?;
        if value.is_finite() {
            Ok(value)
        } else {
            Err(error_at(line, ImportErrorKind::NonFinite { what }))
        }
    }

    /// A number stored as `f32`, which must be finite there too.
    fn number_f32(&mut self, what: &'static str) -> Result<f32, ImportError> {
        let line = self.lex.peek()?.line;
        let value = self.number(what)? as f32;
        if value.is_finite() {
            Ok(value)
        } else {
            Err(error_at(line, ImportErrorKind::NonFinite { what }))
        }
    }

    fn vec3(&mut self, what: &'static str) -> Result<[f64; 3], ImportError> {
        Ok([self.number(what)?, self.number(what)?, self.number(what)?])
    }

    /// A quoted string; an unquoted word is accepted too.
    fn string(&mut self, what: &str) -> Result<&'a str, ImportError> {
        let token = self.lex.peek()?;
        match token.tok {
            Tok::Str(text) | Tok::Word(text) => {
                self.lex.next()?;
                Ok(text)
            }
            _ => Err(self.unexpected(token, what)),
        }
    }

    // --- counted lists ------------------------------------------------------------------

    /// How many more elements of this budget the limits allow.
    fn headroom(&self, budget: Budget) -> u64 {
        // Render vertices are u32 and up to three per face.
        let max_vertices = self.limits.max_vertices.min(u64::from(u32::MAX));
        let max_faces = self.limits.max_triangles.min(u64::from(u32::MAX / 3));
        match budget {
            Budget::Positions => max_vertices.saturating_sub(self.positions_used),
            Budget::Faces => max_faces.saturating_sub(self.faces_used),
            Budget::TexVertices => max_vertices,
            Budget::TexFaces => max_faces,
            Budget::Materials => MAX_MATERIALS,
        }
    }

    /// Reads a declared count (`*MESH_NUMVERTEX 8`) and checks it, before reserving
    /// anything, against the limits and — if the elements are still to come — against
    /// what the rest of the input could hold.
    fn declare<T>(&mut self, list: &mut List<T>, line: usize) -> Result<(), ImportError> {
        let counted = list.counted;
        let value = self.unsigned(counted.count)?;
        if let Some((_, first)) = list.declared {
            return Err(syntax(
                line,
                format!("{} repeated (first at line {first})", counted.count),
            ));
        }
        let limit = self.headroom(counted.budget);
        if value > limit {
            return Err(error_at(
                line,
                ImportErrorKind::TooLarge {
                    what: counted.count,
                    value,
                    limit,
                },
            ));
        }
        let still_to_come = list.entries.is_empty();
        if still_to_come {
            let fits = self.lex.remaining() as u64 / counted.min_bytes;
            if value > fits {
                return Err(error_at(
                    line,
                    ImportErrorKind::TooLarge {
                        what: counted.beyond_input,
                        value,
                        limit: fits,
                    },
                ));
            }
        }
        // Both checks bound the value by limits that fit in memory.
        let count = usize::try_from(value).unwrap_or(usize::MAX);
        if still_to_come {
            list.entries.reserve_exact(count);
        }
        list.declared = Some((count, line));
        Ok(())
    }

    /// Adds an element, refusing to grow past the limit even without a declared count.
    fn push<T>(&mut self, list: &mut List<T>, entry: Entry<T>) -> Result<(), ImportError> {
        let limit = self.headroom(list.counted.budget);
        if list.entries.len() as u64 >= limit {
            return Err(error_at(
                entry.line,
                ImportErrorKind::TooLarge {
                    what: list.counted.element,
                    value: list.entries.len() as u64 + 1,
                    limit,
                },
            ));
        }
        list.entries.push(entry);
        Ok(())
    }

    /// Marks the list block as read (a second one is an error) and opens it.
    fn open_list<T>(
        &mut self,
        list: &mut List<T>,
        what: &'a str,
        line: usize,
    ) -> Result<Block<'a>, ImportError> {
        if let Some(first) = list.opened {
            return Err(syntax(
                line,
                format!("{what} repeated (first at line {first})"),
            ));
        }
        list.opened = Some(line);
        self.open(what, line)
    }

    /// Reads a list block of `index value` elements such as `*MESH_VERTEX_LIST`.
    fn simple_list<T>(
        &mut self,
        list: &mut List<T>,
        what: &'a str,
        line: usize,
        mut value: impl FnMut(&mut Self) -> Result<T, ImportError>,
    ) -> Result<(), ImportError> {
        let block = self.open_list(list, what, line)?;
        while let Some((keyword, line)) = self.next_keyword(Some(&block))? {
            if keyword == list.counted.element {
                let index = self.integer(list.counted.noun)?;
                let value = value(self)?;
                self.push(list, Entry { index, line, value })?;
            }
        }
        Ok(())
    }

    /// Puts the elements in written-index order, checking the declared count, the range
    /// of every index and that no index repeats (so none is missing either).
    fn resolve<T>(&mut self, list: List<T>) -> Result<Vec<Entry<T>>, ImportError> {
        let counted = list.counted;
        let found = list.entries.len();
        let count = match list.declared {
            Some((declared, line)) if declared != found => {
                return Err(error_at(
                    line,
                    ImportErrorKind::CountMismatch {
                        what: counted.count,
                        declared,
                        found,
                    },
                ));
            }
            _ => found,
        };
        match counted.budget {
            Budget::Positions => self.positions_used += count as u64,
            Budget::Faces => self.faces_used += count as u64,
            Budget::TexVertices | Budget::TexFaces | Budget::Materials => {}
        }
        let mut slots: Vec<Option<Entry<T>>> = (0..count).map(|_| None).collect();
        for entry in list.entries {
            let slot = usize::try_from(entry.index)
                .ok()
                .and_then(|i| slots.get_mut(i));
            match slot {
                None => {
                    return Err(error_at(
                        entry.line,
                        ImportErrorKind::IndexOutOfRange {
                            what: counted.noun,
                            index: entry.index,
                            count,
                        },
                    ));
                }
                Some(Some(first)) => {
                    return Err(syntax(
                        entry.line,
                        format!(
                            "{} {} repeated (first at line {})",
                            counted.element, entry.index, first.line
                        ),
                    ));
                }
                Some(slot) => *slot = Some(entry),
            }
        }
        // `count` entries in `count` distinct slots: every slot is filled.
        Ok(slots.into_iter().flatten().collect())
    }
}

/// Checks the three corners of a face against the count of what they refer to.
fn check_refs(
    corners: [i64; 3],
    count: usize,
    target: &Counted,
    line: usize,
) -> Result<[u32; 3], ImportError> {
    let mut checked = [0; 3];
    for (out, index) in checked.iter_mut().zip(corners) {
        *out = usize::try_from(index)
            .ok()
            .filter(|&i| i < count)
            .and_then(|i| u32::try_from(i).ok())
            .ok_or_else(|| {
                error_at(
                    line,
                    ImportErrorKind::IndexOutOfRange {
                        what: target.noun,
                        index,
                        count,
                    },
                )
            })?;
    }
    Ok(checked)
}

// ---------------------------------------------------------------------------------------
// Parsing: the sections facefit reads
// ---------------------------------------------------------------------------------------

/// Everything the parser kept, before assembly.
struct ParsedFile {
    objects: Vec<ParsedObject>,
    materials: Vec<ParsedMaterial>,
}

/// A top-level material and its sub-materials (in written-index order).
struct ParsedMaterial {
    material: Material,
    subs: Vec<Material>,
}

/// A `*GEOMOBJECT` with a `*MESH`, indices already checked.
struct ParsedObject {
    name: String,
    /// Line of the `*GEOMOBJECT` keyword.
    line: usize,
    parent: Option<String>,
    node_tm: Option<NodeTm>,
    /// `*MATERIAL_REF` and its line.
    material_ref: Option<(u64, usize)>,
    mesh: ParsedMesh,
}

/// A `*MESH` in written-index order, in facefit's frame and UV convention.
struct ParsedMesh {
    positions: Vec<Point3<f64>>,
    faces: Vec<Face>,
    /// Texture vertices as glTF UVs.
    tex_vertices: Vec<[f32; 2]>,
    file_normals: Option<Vec<[Vector3<f32>; 3]>>,
}

/// One `*MESH_FACE` with its `*MESH_TFACE`.
#[derive(Debug, Clone, Copy)]
struct Face {
    /// Position indices within the object.
    corners: [u32; 3],
    /// Texture-vertex indices within the object, if the object has texture faces.
    uv: Option<[u32; 3]>,
    /// Smoothing-group bit mask.
    smoothing: u32,
    /// `*MESH_MTLID`.
    material_id: u64,
}

/// A face as read, its indices not yet checked.
#[derive(Debug)]
struct RawFace {
    corners: [i64; 3],
    smoothing: u32,
    material_id: u64,
}

/// `*MESH_NORMALS` as read.
#[derive(Debug, Default)]
struct RawNormals {
    /// `*MESH_FACENORMAL`: face index, normal (Max frame), line.
    faces: Vec<(i64, [f64; 3], usize)>,
    /// `*MESH_VERTEXNORMAL`: face index (of the preceding face normal), vertex index,
    /// normal (Max frame), line.
    corners: Vec<(i64, i64, [f64; 3], usize)>,
}

/// Smoothing group `g` (1-based, as printed) as a bit: `1 << ((g − 1) mod 32)`; groups
/// ≤ 0 smooth with nothing.
fn smoothing_bit(group: i64) -> u32 {
    if group <= 0 {
        return 0;
    }
    // In 0..32, so the conversion cannot fail.
    u32::try_from((group - 1) % 32).map_or(0, |shift| 1 << shift)
}

/// sRGB-encoded colour component (as picked in 3ds Max) to linear, for glTF factors.
fn srgb_to_linear(c: f64) -> f32 {
    let c = c.clamp(0.0, 1.0);
    let linear = if c <= 0.04045 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    };
    linear as f32
}

impl<'a> Parser<'a, '_> {
    /// The whole file: the header, then sections; `*GROUP` blocks are entered (their
    /// objects count as top-level ones) without recursion.
    fn file(&mut self) -> Result<ParsedFile, ImportError> {
        let header = self.lex.next()?;
        if header.tok != Tok::Keyword("*3DSMAX_ASCIIEXPORT") {
            return Err(error_at(
                header.line,
                ImportErrorKind::BadMagic {
                    expected: "ASE (*3DSMAX_ASCIIEXPORT)",
                },
            ));
        }
        let mut objects = Vec::new();
        let mut materials: Option<(Vec<ParsedMaterial>, usize)> = None;
        let mut groups: Vec<Block<'a>> = Vec::new();
        loop {
            let Some((keyword, line)) = self.next_keyword(groups.last())? else {
                if groups.pop().is_some() {
                    continue;
                }
                break;
            };
            match keyword {
                "*MATERIAL_LIST" => match materials {
                    None => materials = Some((self.material_list(line)?, line)),
                    Some((_, first)) => self.warnings.push(
                        line,
                        format!("second *MATERIAL_LIST ignored (first at line {first})"),
                    ),
                },
                "*GEOMOBJECT" => objects.extend(self.geomobject(line)?),
                "*GROUP" => groups.push(self.open("*GROUP", line)?),
                _ => {}
            }
        }
        Ok(ParsedFile {
            objects,
            materials: materials.map(|(m, _)| m).unwrap_or_default(),
        })
    }

    /// `*MATERIAL_LIST { *MATERIAL_COUNT n  *MATERIAL i { … } … }`.
    fn material_list(&mut self, line: usize) -> Result<Vec<ParsedMaterial>, ImportError> {
        let mut list = List::new(&MATERIALS);
        let block = self.open_list(&mut list, "*MATERIAL_LIST", line)?;
        while let Some((keyword, line)) = self.next_keyword(Some(&block))? {
            match keyword {
                "*MATERIAL_COUNT" => self.declare(&mut list, line)?,
                "*MATERIAL" => {
                    let index = self.integer("material index")?;
                    let value = self.material("*MATERIAL", line, true)?;
                    self.push(&mut list, Entry { index, line, value })?;
                }
                _ => {}
            }
        }
        Ok(self.resolve(list)?.into_iter().map(|e| e.value).collect())
    }

    /// A `*MATERIAL` or `*SUBMATERIAL` block. Sub-materials are read one level deep
    /// (`with_subs`), which is what `*MESH_MTLID` can address; deeper ones are skipped.
    fn material(
        &mut self,
        what: &'a str,
        line: usize,
        with_subs: bool,
    ) -> Result<ParsedMaterial, ImportError> {
        let block = self.open(what, line)?;
        let mut material = Material::named("");
        let mut subs = List::new(&SUB_MATERIALS);
        while let Some((keyword, line)) = self.next_keyword(Some(&block))? {
            match keyword {
                "*MATERIAL_NAME" => material.name = self.string("material name")?.to_string(),
                "*MATERIAL_DIFFUSE" => {
                    let rgb = self.vec3("*MATERIAL_DIFFUSE colour")?;
                    let [r, g, b] = rgb.map(srgb_to_linear);
                    material.base_color = [r, g, b, material.base_color[3]];
                }
                "*MATERIAL_TRANSPARENCY" => {
                    let transparency = self.number("*MATERIAL_TRANSPARENCY")?;
                    material.base_color[3] = (1.0 - transparency.clamp(0.0, 1.0)) as f32;
                }
                "*MAP_DIFFUSE" => self.diffuse_map(&mut material, line)?,
                "*NUMSUBMTLS" if with_subs => self.declare(&mut subs, line)?,
                "*SUBMATERIAL" if with_subs => {
                    let index = self.integer("sub-material index")?;
                    let value = self.material("*SUBMATERIAL", line, false)?.material;
                    self.push(&mut subs, Entry { index, line, value })?;
                }
                "*SUBMATERIAL" => self
                    .warnings
                    .push(line, "sub-material of a sub-material ignored"),
                _ => {}
            }
        }
        Ok(ParsedMaterial {
            material,
            subs: self.resolve(subs)?.into_iter().map(|e| e.value).collect(),
        })
    }

    /// `*MAP_DIFFUSE { *BITMAP "…" *UVW_U_OFFSET f … }` into the base-colour texture and
    /// its UV transform (kept in 3ds Max `*UVW_*` semantics, angle in radians).
    fn diffuse_map(&mut self, material: &mut Material, line: usize) -> Result<(), ImportError> {
        let block = self.open("*MAP_DIFFUSE", line)?;
        let mut bitmap = None;
        let mut transform = UvTransform {
            offset: [0.0, 0.0],
            scale: [1.0, 1.0],
            rotation: 0.0,
        };
        while let Some((keyword, _)) = self.next_keyword(Some(&block))? {
            match keyword {
                "*BITMAP" => {
                    let path = self.string("bitmap path")?;
                    // "None" is how the exporter writes a map slot without an image.
                    bitmap = (!path.is_empty() && !path.eq_ignore_ascii_case("none"))
                        .then(|| path.replace('\\', "/"));
                }
                "*UVW_U_OFFSET" => transform.offset[0] = self.number_f32("*UVW_U_OFFSET")?,
                "*UVW_V_OFFSET" => transform.offset[1] = self.number_f32("*UVW_V_OFFSET")?,
                "*UVW_U_TILING" => transform.scale[0] = self.number_f32("*UVW_U_TILING")?,
                "*UVW_V_TILING" => transform.scale[1] = self.number_f32("*UVW_V_TILING")?,
                "*UVW_ANGLE" => transform.rotation = self.number_f32("*UVW_ANGLE")?,
                _ => {}
            }
        }
        let identity = transform.offset == [0.0, 0.0]
            && transform.scale == [1.0, 1.0]
            && transform.rotation == 0.0;
        if bitmap.is_some() {
            material.uv_transform = (!identity).then_some(transform);
        }
        material.base_color_texture = bitmap;
        Ok(())
    }

    /// A `*GEOMOBJECT`; `None` if it has no `*MESH`.
    fn geomobject(&mut self, line: usize) -> Result<Option<ParsedObject>, ImportError> {
        let block = self.open("*GEOMOBJECT", line)?;
        let mut name = None;
        let mut parent = None;
        let mut node_tm = None;
        let mut mesh = None;
        let mut material_ref = None;
        while let Some((keyword, kw_line)) = self.next_keyword(Some(&block))? {
            match keyword {
                "*NODE_NAME" => name = Some(self.string("object name")?.to_string()),
                "*NODE_PARENT" => parent = Some(self.string("parent name")?.to_string()),
                "*NODE_TM" if node_tm.is_none() => node_tm = Some(self.node_tm(kw_line)?),
                "*MESH" if mesh.is_none() => mesh = Some(self.mesh(kw_line)?),
                "*MESH" => self
                    .warnings
                    .push(kw_line, "second *MESH in one *GEOMOBJECT ignored"),
                "*MATERIAL_REF" => {
                    material_ref = Some((self.unsigned("*MATERIAL_REF")?, kw_line));
                }
                _ => {}
            }
        }
        let Some(mesh) = mesh else {
            return Ok(None);
        };
        let name = name.unwrap_or_else(|| {
            self.warnings.push(line, "*GEOMOBJECT without *NODE_NAME");
            format!("unnamed (line {line})")
        });
        Ok(Some(ParsedObject {
            name,
            line,
            parent,
            node_tm,
            material_ref,
            mesh,
        }))
    }

    /// `*NODE_TM { … *TM_ROW0 f f f … *TM_ROW3 f f f … }`.
    fn node_tm(&mut self, line: usize) -> Result<NodeTm, ImportError> {
        let block = self.open("*NODE_TM", line)?;
        let mut tm = NodeTm::default();
        while let Some((keyword, _)) = self.next_keyword(Some(&block))? {
            let row = match keyword {
                "*TM_ROW0" => 0,
                "*TM_ROW1" => 1,
                "*TM_ROW2" => 2,
                "*TM_ROW3" => 3,
                _ => continue,
            };
            let value = self.vec3("*TM_ROW value")?;
            if let Some(slot) = tm.rows.get_mut(row) {
                *slot = value;
            }
        }
        Ok(tm)
    }

    /// A static `*MESH`: counts and lists in any order, then every index checked.
    fn mesh(&mut self, line: usize) -> Result<ParsedMesh, ImportError> {
        let block = self.open("*MESH", line)?;
        let mut vertices = List::new(&VERTICES);
        let mut faces = List::new(&FACES);
        let mut tex_vertices = List::new(&TEX_VERTICES);
        let mut tex_faces = List::new(&TEX_FACES);
        let mut normals: Option<(RawNormals, usize)> = None;
        while let Some((keyword, line)) = self.next_keyword(Some(&block))? {
            match keyword {
                "*MESH_NUMVERTEX" => self.declare(&mut vertices, line)?,
                "*MESH_NUMFACES" => self.declare(&mut faces, line)?,
                "*MESH_NUMTVERTEX" => self.declare(&mut tex_vertices, line)?,
                "*MESH_NUMTVFACES" => self.declare(&mut tex_faces, line)?,
                "*MESH_VERTEX_LIST" => {
                    self.simple_list(&mut vertices, keyword, line, |p| {
                        p.vec3("*MESH_VERTEX coordinate")
                    })?;
                }
                "*MESH_TVERTLIST" => {
                    self.simple_list(&mut tex_vertices, keyword, line, |p| {
                        let u = p.number_f32("*MESH_TVERT coordinate")?;
                        let v = p.number_f32("*MESH_TVERT coordinate")?;
                        // w, if written, is unused and skipped as an extra argument.
                        Ok([u, 1.0 - v])
                    })?;
                }
                "*MESH_TFACELIST" => {
                    self.simple_list(&mut tex_faces, keyword, line, |p| {
                        let what = "texture vertex index";
                        Ok([p.integer(what)?, p.integer(what)?, p.integer(what)?])
                    })?;
                }
                "*MESH_FACE_LIST" => self.face_list(&mut faces, line)?,
                "*MESH_NORMALS" if normals.is_none() => {
                    normals = Some((self.normals(line)?, line));
                }
                "*MESH_NORMALS" => self
                    .warnings
                    .push(line, "second *MESH_NORMALS in one *MESH ignored"),
                _ => {}
            }
        }

        // Where a texture-face count mismatch is reported: its declaration, or its list.
        let tex_faces_line = tex_faces
            .declared
            .map(|(_, line)| line)
            .or(tex_faces.opened)
            .unwrap_or(line);
        let has_tex_faces = tex_faces.is_present();
        let vertices = self.resolve(vertices)?;
        let faces = self.resolve(faces)?;
        let tex_vertices = self.resolve(tex_vertices)?;
        let tex_faces = self.resolve(tex_faces)?;

        let mut parsed = Vec::with_capacity(faces.len());
        for face in &faces {
            parsed.push(Face {
                corners: check_refs(face.value.corners, vertices.len(), &VERTICES, face.line)?,
                uv: None,
                smoothing: face.value.smoothing,
                material_id: face.value.material_id,
            });
        }
        if has_tex_faces {
            if tex_faces.len() != faces.len() {
                return Err(error_at(
                    tex_faces_line,
                    ImportErrorKind::CountMismatch {
                        what: "*MESH_NUMTVFACES against *MESH_NUMFACES",
                        declared: tex_faces.len(),
                        found: faces.len(),
                    },
                ));
            }
            for (face, tex_face) in parsed.iter_mut().zip(&tex_faces) {
                let count = tex_vertices.len();
                face.uv = Some(check_refs(
                    tex_face.value,
                    count,
                    &TEX_VERTICES,
                    tex_face.line,
                )?);
            }
        } else if !tex_vertices.is_empty() {
            self.warnings.push(
                line,
                "*MESH_TVERTLIST without *MESH_TFACELIST: texture coordinates unused",
            );
        }
        let file_normals = normals.map(|(n, line)| self.match_normals(n, &parsed, line));
        Ok(ParsedMesh {
            positions: vertices
                .into_iter()
                .map(|e| Point3::from(to_y_up(e.value)))
                .collect(),
            faces: parsed,
            tex_vertices: tex_vertices.into_iter().map(|e| e.value).collect(),
            file_normals,
        })
    }

    /// `*MESH_FACE_LIST`: each `*MESH_FACE i: A: a B: b C: c AB: … BC: … CA: …` may be
    /// followed by `*MESH_SMOOTHING g,g,…` (possibly empty) and `*MESH_MTLID m`, which
    /// belong to the face before them.
    fn face_list(&mut self, faces: &mut List<RawFace>, line: usize) -> Result<(), ImportError> {
        let block = self.open_list(faces, "*MESH_FACE_LIST", line)?;
        while let Some((keyword, line)) = self.next_keyword(Some(&block))? {
            match keyword {
                "*MESH_FACE" => {
                    let index = self.integer("face index")?;
                    let corners = self.face_corners(line)?;
                    let value = RawFace {
                        corners,
                        smoothing: 0,
                        material_id: 0,
                    };
                    self.push(faces, Entry { index, line, value })?;
                }
                "*MESH_SMOOTHING" => {
                    let mask = self.smoothing_groups()?;
                    match faces.entries.last_mut() {
                        Some(face) => face.value.smoothing = mask,
                        None => self
                            .warnings
                            .push(line, "*MESH_SMOOTHING before any *MESH_FACE ignored"),
                    }
                }
                "*MESH_MTLID" => {
                    let id = self.unsigned("*MESH_MTLID")?;
                    match faces.entries.last_mut() {
                        Some(face) => face.value.material_id = id,
                        None => self
                            .warnings
                            .push(line, "*MESH_MTLID before any *MESH_FACE ignored"),
                    }
                }
                _ => {}
            }
        }
        Ok(())
    }

    /// The `A:`, `B:`, `C:` corners of a face line (labels in either case, `:` optional);
    /// the edge-visibility flags `AB:`, `BC:`, `CA:` are skipped.
    fn face_corners(&mut self, line: usize) -> Result<[i64; 3], ImportError> {
        let mut corners = [None; 3];
        while let Some(token) = self.arg()? {
            let slot = match token.tok {
                Tok::Word("A" | "a") => 0,
                Tok::Word("B" | "b") => 1,
                Tok::Word("C" | "c") => 2,
                _ => continue,
            };
            if self.lex.peek()?.tok == Tok::Colon {
                self.lex.next()?;
            }
            let index = self.integer("face corner index")?;
            if let Some(corner) = corners.get_mut(slot) {
                *corner = Some(index);
            }
        }
        match corners {
            [Some(a), Some(b), Some(c)] => Ok([a, b, c]),
            _ => Err(syntax(line, "*MESH_FACE needs corners A:, B: and C:")),
        }
    }

    /// The groups after `*MESH_SMOOTHING` as a bit mask; an empty list is 0.
    fn smoothing_groups(&mut self) -> Result<u32, ImportError> {
        let mut mask = 0;
        while let Some(token) = self.arg()? {
            match token.tok {
                Tok::Comma => {}
                Tok::Word(word) => {
                    let group: i64 = word.parse().map_err(|_| {
                        syntax(
                            token.line,
                            format!("expected a smoothing group, found {}", token.tok),
                        )
                    })?;
                    mask |= smoothing_bit(group);
                }
                found => {
                    return Err(syntax(
                        token.line,
                        format!("expected a smoothing group, found {found}"),
                    ));
                }
            }
        }
        Ok(mask)
    }

    /// `*MESH_NORMALS { (*MESH_FACENORMAL f n n n (*MESH_VERTEXNORMAL v n n n){3})* }`.
    fn normals(&mut self, line: usize) -> Result<RawNormals, ImportError> {
        let block = self.open("*MESH_NORMALS", line)?;
        let mut normals = RawNormals::default();
        while let Some((keyword, line)) = self.next_keyword(Some(&block))? {
            match keyword {
                "*MESH_FACENORMAL" => {
                    let face = self.integer("face index")?;
                    let n = self.vec3("*MESH_FACENORMAL component")?;
                    normals.faces.push((face, n, line));
                }
                "*MESH_VERTEXNORMAL" => {
                    let vertex = self.integer("vertex index")?;
                    let n = self.vec3("*MESH_VERTEXNORMAL component")?;
                    match normals.faces.last() {
                        Some(&(face, _, _)) => normals.corners.push((face, vertex, n, line)),
                        None => self.warnings.push(
                            line,
                            "*MESH_VERTEXNORMAL before any *MESH_FACENORMAL ignored",
                        ),
                    }
                }
                _ => {}
            }
        }
        Ok(normals)
    }

    /// Places each `*MESH_VERTEXNORMAL v` at the corner of its face whose vertex is `v`
    /// (the file lists them by vertex, not by corner). Mismatches are warnings: these
    /// normals are metadata, facefit recomputes its own.
    fn match_normals(
        &mut self,
        normals: RawNormals,
        faces: &[Face],
        line: usize,
    ) -> Vec<[Vector3<f32>; 3]> {
        let to_f32 = |n: [f64; 3]| Vector3::from(to_y_up(n)).cast::<f32>();
        let mut out = vec![[Vector3::zeros(); 3]; faces.len()];
        let mut given = vec![[false; 3]; faces.len()];
        let slot = |face: i64| usize::try_from(face).ok().filter(|&f| f < faces.len());
        for (face, n, line) in normals.faces {
            match slot(face).and_then(|f| out.get_mut(f)) {
                Some(corners) => *corners = [to_f32(n); 3],
                None => self.warnings.push(
                    line,
                    format!("*MESH_FACENORMAL of face {face}, which does not exist"),
                ),
            }
        }
        for (face, vertex, n, line) in normals.corners {
            let corner = slot(face).and_then(|f| {
                let k = faces
                    .get(f)?
                    .corners
                    .iter()
                    .position(|&c| i64::from(c) == vertex)?;
                Some((f, k))
            });
            match corner {
                Some((f, k)) => {
                    if let (Some(o), Some(g)) = (out.get_mut(f), given.get_mut(f)) {
                        o[k] = to_f32(n);
                        g[k] = true;
                    }
                }
                None => self.warnings.push(
                    line,
                    format!("*MESH_VERTEXNORMAL {vertex} is not a corner of face {face}"),
                ),
            }
        }
        if let Some(f) = given.iter().position(|g| g != &[true; 3]) {
            let missing = given.iter().filter(|g| *g != &[true; 3]).count();
            self.warnings.push(
                line,
                format!(
                    "{missing} face(s) lack vertex normals (first: face {f}); their face normal is used"
                ),
            );
        }
        out
    }
}

// ---------------------------------------------------------------------------------------
// Assembly
// ---------------------------------------------------------------------------------------

/// Texture-vertex key of a corner without texture coordinates.
const NO_UV: u32 = u32::MAX;

/// A material slot of the mesh: top-level material and sub-material, if any.
type MaterialKey = (usize, Option<usize>);

/// An object's faces with one material, each with its index in the object.
type FaceGroup = (Option<MaterialKey>, Vec<(u32, Face)>);

fn too_many_vertices() -> ImportError {
    ImportError::new(
        FORMAT,
        Location::File,
        ImportErrorKind::TooLarge {
            what: "render vertices",
            value: u64::from(u32::MAX) + 1,
            limit: u64::from(u32::MAX),
        },
    )
}

/// An object's faces by material slot, in order of first use: `*MATERIAL_REF` picks
/// the top-level material and `*MESH_MTLID` its sub-material, modulo their number.
fn group_by_material(faces: &[Face], top: Option<(usize, &ParsedMaterial)>) -> Vec<FaceGroup> {
    let mut groups: Vec<FaceGroup> = Vec::new();
    let mut group_of: HashMap<Option<MaterialKey>, usize> = HashMap::new();
    for (index, face) in faces.iter().copied().enumerate() {
        let key = top.map(|(material, parsed)| {
            let subs = parsed.subs.len() as u64;
            let sub = (subs > 0).then(|| (face.material_id % subs.max(1)) as usize);
            (material, sub)
        });
        let g = *group_of.entry(key).or_insert_with(|| {
            groups.push((key, Vec::new()));
            groups.len() - 1
        });
        if let Some((_, group)) = groups.get_mut(g) {
            // At most u32::MAX / 3 faces pass the limits.
            group.push((u32::try_from(index).unwrap_or(u32::MAX), face));
        }
    }
    groups
}

/// The material of a slot: the top-level one or its sub-material.
fn chosen_material(materials: &[ParsedMaterial], (top, sub): MaterialKey) -> Material {
    let top = materials.get(top);
    let chosen = match sub {
        Some(sub) => top.and_then(|m| m.subs.get(sub)),
        None => top.map(|m| &m.material),
    };
    chosen.cloned().unwrap_or_else(|| Material::named(""))
}

/// Builds the mesh: positions in file order; render vertices keyed by (position,
/// texture vertex, smoothing mask), faces without a group getting their own; one part
/// per (object, material) in first-use order.
fn assemble(file: ParsedFile, mut warnings: Warnings) -> Result<AseScene, ImportError> {
    let ParsedFile { objects, materials } = file;
    let with_uvs = objects
        .iter()
        .any(|o| o.mesh.faces.iter().any(|f| f.uv.is_some()));
    let mut mesh = Mesh::default();
    let mut uvs = Vec::new();
    let mut material_slots: HashMap<MaterialKey, usize> = HashMap::new();
    let mut sources = Vec::with_capacity(objects.len());
    let mut metadata = Vec::with_capacity(objects.len());

    for object in objects {
        let top = object.material_ref.and_then(|(index, line)| {
            let found = usize::try_from(index)
                .ok()
                .and_then(|i| Some((i, materials.get(i)?)));
            if found.is_none() {
                warnings.push(
                    line,
                    format!(
                        "*MATERIAL_REF {index} of {} is out of range ({} materials)",
                        object.name,
                        materials.len()
                    ),
                );
            }
            found
        });
        let ParsedMesh {
            positions,
            faces,
            tex_vertices,
            file_normals,
        } = object.mesh;
        if with_uvs && faces.first().is_some_and(|f| f.uv.is_none()) {
            warnings.push(
                object.line,
                format!(
                    "{} has no texture coordinates; its UVs are (0, 0)",
                    object.name
                ),
            );
        }

        let groups = group_by_material(&faces, top);
        let base = u32::try_from(mesh.positions.len()).map_err(|_| too_many_vertices())?;
        let first_position = mesh.positions.len();
        mesh.positions.extend(positions);
        let first_part = mesh.parts.len();
        // (position, texture vertex, smoothing mask, face if faceted) → render vertex.
        let mut render: HashMap<(u32, u32, u32, u32), u32> = HashMap::new();
        for (key, group) in groups {
            let start = mesh.triangles.len();
            for (i, face) in group {
                let uv_corners = face.uv.unwrap_or([NO_UV; 3]);
                // Smoothing group 0 smooths with nothing, so such a face shares no
                // render vertex: `recompute_normals` smooths over shared ones.
                let faceted = if face.smoothing == 0 { i } else { u32::MAX };
                let mut triangle = [0; 3];
                for (slot, (&corner, &uv)) in triangle
                    .iter_mut()
                    .zip(face.corners.iter().zip(&uv_corners))
                {
                    let position = base.checked_add(corner).ok_or_else(too_many_vertices)?;
                    *slot = match render.entry((position, uv, face.smoothing, faceted)) {
                        MapEntry::Occupied(e) => *e.get(),
                        MapEntry::Vacant(e) => {
                            let v = u32::try_from(mesh.vertex_position.len())
                                .map_err(|_| too_many_vertices())?;
                            mesh.vertex_position.push(position);
                            if with_uvs {
                                let uv = usize::try_from(uv).ok().and_then(|t| tex_vertices.get(t));
                                uvs.push(uv.copied().unwrap_or([0.0, 0.0]));
                            }
                            *e.insert(v)
                        }
                    };
                }
                mesh.triangles.push(triangle);
                mesh.smoothing_groups.push(face.smoothing);
            }
            let material = key.map(|key| {
                *material_slots.entry(key).or_insert_with(|| {
                    mesh.materials.push(chosen_material(&materials, key));
                    mesh.materials.len() - 1
                })
            });
            mesh.parts.push(Part {
                name: object.name.clone(),
                material,
                triangles: start..mesh.triangles.len(),
            });
        }

        sources.push(SourceObject {
            name: object.name.clone(),
            vertices: mesh.positions.len() - first_position,
            triangles: faces.len(),
            uvs: tex_vertices.len(),
            normals: file_normals.is_some(),
            material: top.map(|(_, m)| m.material.name.clone()),
        });
        metadata.push(AseObject {
            name: object.name,
            parent: object.parent,
            node_tm: object.node_tm,
            positions: first_position..mesh.positions.len(),
            parts: first_part..mesh.parts.len(),
            file_normals,
        });
    }

    if mesh.triangles.is_empty() {
        return Err(ImportError::new(
            FORMAT,
            Location::File,
            ImportErrorKind::Empty,
        ));
    }
    mesh.uvs = with_uvs.then_some(uvs);
    mesh.validate().map_err(|e| {
        ImportError::new(
            FORMAT,
            Location::File,
            ImportErrorKind::Syntax(format!("invalid mesh: {e}")),
        )
    })?;
    let approximated = mesh.recompute_normals();
    if approximated > 0 {
        warnings.0.push(format!(
            "{approximated} vertices have so many overlapping smoothing groups that they \
             were smoothed with their lowest group only"
        ));
    }
    Ok(AseScene {
        imported: Imported {
            mesh,
            objects: sources,
            warnings: warnings.0,
        },
        objects: metadata,
    })
}
