// mcapcheck: an MCAP check by a reader that is not jointflow's code (the
// foxglove/mcap Go library, and santhosh-tekuri/jsonschema for the schemas).
//
//	go run . FILE.mcap [FILE.mcap ...]
//
// For each file: magic at both ends; every record read in order by the Go
// lexer with chunk CRCs validated; the data-section CRC (DataEnd) and the
// summary CRC (Footer) recomputed; every chunk index pointing at its chunk
// (times, compression, sizes), every message index entry pointing at a
// message of its channel with its log time, the statistics equal to what
// the linear read counted, the indexed log-time-ordered read yielding the
// same messages; every channel with a jsonschema schema and json messages,
// and every message valid against its channel's schema. Channels without a
// schema are an error unless their metadata says jointflow.invalid=true.
// Prints a JSON report per file; exits 1 if any check failed.
package main

import (
	"bytes"
	"encoding/binary"
	"encoding/json"
	"errors"
	"fmt"
	"hash/crc32"
	"io"
	"os"

	"github.com/foxglove/mcap/go/mcap"
	"github.com/klauspost/compress/zstd"
	"github.com/pierrec/lz4/v4"
	"github.com/santhosh-tekuri/jsonschema/v6"
)

type report struct {
	File     string                    `json:"file"`
	OK       bool                      `json:"ok"`
	Errors   []string                  `json:"errors"`
	Messages uint64                    `json:"messages"`
	Chunks   int                       `json:"chunks"`
	Channels map[string]*channelReport `json:"channels"`
	Metadata []string                  `json:"metadata"`
}

type channelReport struct {
	Schema   string `json:"schema"`
	Messages uint64 `json:"messages"`
	Invalid  uint64 `json:"invalid"`
}

func (r *report) fail(format string, args ...any) {
	if len(r.Errors) < 50 {
		r.Errors = append(r.Errors, fmt.Sprintf(format, args...))
	}
}

func main() {
	if len(os.Args) < 2 {
		fmt.Fprintln(os.Stderr, "usage: mcapcheck FILE.mcap ...")
		os.Exit(2)
	}
	ok := true
	for _, path := range os.Args[1:] {
		r := check(path)
		r.OK = len(r.Errors) == 0
		ok = ok && r.OK
		out, _ := json.Marshal(r)
		fmt.Println(string(out))
	}
	if !ok {
		os.Exit(1)
	}
}

func check(path string) *report {
	r := &report{File: path, Errors: []string{}, Channels: map[string]*channelReport{}, Metadata: []string{}}
	data, err := os.ReadFile(path)
	if err != nil {
		r.fail("read: %v", err)
		return r
	}
	if len(data) < 8+37+8 || !bytes.Equal(data[:8], mcap.Magic) || !bytes.Equal(data[len(data)-8:], mcap.Magic) {
		r.fail("magic missing at the start or the end (file cut short?)")
		return r
	}

	// 1. Linear read of every record, chunk CRCs validated.
	lexer, err := mcap.NewLexer(bytes.NewReader(data), &mcap.LexerOptions{ValidateChunkCRCs: true})
	if err != nil {
		r.fail("lexer: %v", err)
		return r
	}
	schemas := map[uint16]*mcap.Schema{}
	channels := map[uint16]*mcap.Channel{}
	compiled := map[uint16]*jsonschema.Schema{}
	linear := map[uint16]uint64{}
	var linearTotal uint64
	buf := make([]byte, 1024)
	for {
		tok, rec, err := lexer.Next(buf)
		if err != nil {
			if errors.Is(err, io.EOF) {
				break
			}
			r.fail("linear read: %v", err)
			return r
		}
		if cap(rec) > cap(buf) {
			buf = rec
		}
		switch tok {
		case mcap.TokenSchema:
			s, err := mcap.ParseSchema(rec)
			if err != nil {
				r.fail("schema record: %v", err)
				continue
			}
			if _, seen := schemas[s.ID]; !seen {
				s.Data = append([]byte(nil), s.Data...)
				schemas[s.ID] = s
			}
		case mcap.TokenChannel:
			c, err := mcap.ParseChannel(rec)
			if err != nil {
				r.fail("channel record: %v", err)
				continue
			}
			if _, seen := channels[c.ID]; seen {
				continue // repeated in the summary section
			}
			channels[c.ID] = c
			cr := &channelReport{}
			r.Channels[channelName(c)] = cr
			if c.SchemaID == 0 {
				if c.Metadata["jointflow.invalid"] != "true" {
					r.fail("channel %q has no schema", c.Topic)
				}
				continue
			}
			s := schemas[c.SchemaID]
			if s == nil {
				r.fail("channel %q: schema %d not defined before it", c.Topic, c.SchemaID)
				continue
			}
			cr.Schema = s.Name
			if s.Encoding != "jsonschema" || c.MessageEncoding != "json" {
				r.fail("channel %q: schema encoding %q, message encoding %q (want jsonschema, json)", c.Topic, s.Encoding, c.MessageEncoding)
				continue
			}
			sch, err := compile(s.Data)
			if err != nil {
				r.fail("channel %q: schema %q does not compile: %v", c.Topic, s.Name, err)
				continue
			}
			compiled[c.ID] = sch
		case mcap.TokenMessage:
			m, err := mcap.ParseMessage(rec)
			if err != nil {
				r.fail("message record: %v", err)
				continue
			}
			c := channels[m.ChannelID]
			if c == nil {
				r.fail("message on undefined channel %d", m.ChannelID)
				continue
			}
			linear[m.ChannelID]++
			linearTotal++
			cr := r.Channels[channelName(c)]
			cr.Messages++
			if sch := compiled[m.ChannelID]; sch != nil {
				inst, err := jsonschema.UnmarshalJSON(bytes.NewReader(m.Data))
				if err == nil {
					err = sch.Validate(inst)
				}
				if err != nil {
					cr.Invalid++
					r.fail("%q message at log time %d does not validate: %v", c.Topic, m.LogTime, oneLine(err))
				}
			}
		case mcap.TokenMetadata:
			md, err := mcap.ParseMetadata(rec)
			if err != nil {
				r.fail("metadata record: %v", err)
				continue
			}
			r.Metadata = append(r.Metadata, md.Name)
		}
	}
	r.Messages = linearTotal

	// 2. Footer, summary CRC, data-section CRC.
	footerAt := len(data) - 8 - (1 + 8 + 20)
	if data[footerAt] != byte(mcap.OpFooter) {
		r.fail("no footer record before the closing magic")
		return r
	}
	footer, err := mcap.ParseFooter(data[footerAt+9 : footerAt+9+20])
	if err != nil {
		r.fail("footer: %v", err)
		return r
	}
	if footer.SummaryStart == 0 {
		r.fail("no summary section (no indexes)")
		return r
	}
	if footer.SummaryCRC != 0 {
		got := crc32.ChecksumIEEE(data[footer.SummaryStart : footerAt+1+8+8+8])
		if got != footer.SummaryCRC {
			r.fail("summary CRC %08x, footer says %08x", got, footer.SummaryCRC)
		}
	} else {
		r.fail("footer has no summary CRC")
	}
	dataEndAt := int(footer.SummaryStart) - (1 + 8 + 4)
	if dataEndAt < 8 || data[dataEndAt] != byte(mcap.OpDataEnd) {
		r.fail("no DataEnd record right before the summary")
	} else {
		want := binary.LittleEndian.Uint32(data[dataEndAt+9:])
		if want == 0 {
			r.fail("DataEnd carries no data-section CRC")
		} else if got := crc32.ChecksumIEEE(data[:dataEndAt]); got != want {
			r.fail("data-section CRC %08x, DataEnd says %08x", got, want)
		}
	}

	// 3. Summary: statistics and indexes.
	reader, err := mcap.NewReader(bytes.NewReader(data))
	if err != nil {
		r.fail("reader: %v", err)
		return r
	}
	info, err := reader.Info()
	if err != nil {
		r.fail("summary: %v", err)
		return r
	}
	if info.Statistics == nil {
		r.fail("no statistics record")
	} else {
		if info.Statistics.MessageCount != linearTotal {
			r.fail("statistics say %d messages, the file holds %d", info.Statistics.MessageCount, linearTotal)
		}
		for id, n := range linear {
			if info.Statistics.ChannelMessageCounts[id] != n {
				r.fail("statistics: channel %d has %d messages, the file holds %d", id, info.Statistics.ChannelMessageCounts[id], n)
			}
		}
		if int(info.Statistics.ChunkCount) != len(info.ChunkIndexes) {
			r.fail("statistics say %d chunks, %d chunk indexes", info.Statistics.ChunkCount, len(info.ChunkIndexes))
		}
	}
	for id, c := range info.Channels {
		if lc := channels[id]; lc == nil || lc.Topic != c.Topic || lc.SchemaID != c.SchemaID {
			r.fail("summary channel %d (%q) differs from the data section", id, c.Topic)
		}
	}
	r.Chunks = len(info.ChunkIndexes)
	var indexed uint64
	for _, ci := range info.ChunkIndexes {
		indexed += checkChunk(r, data, ci, channels)
	}
	if indexed != linearTotal {
		r.fail("message indexes list %d messages, the file holds %d", indexed, linearTotal)
	}
	for _, mi := range info.MetadataIndexes {
		end := mi.Offset + mi.Length
		if end > uint64(len(data)) || data[mi.Offset] != byte(mcap.OpMetadata) {
			r.fail("metadata index %q points at no metadata record", mi.Name)
			continue
		}
		md, err := mcap.ParseMetadata(data[mi.Offset+9 : end])
		if err != nil || md.Name != mi.Name {
			r.fail("metadata index %q points at another record", mi.Name)
		}
	}

	// 4. The indexed reader, in log-time order, yields every message once.
	it, err := reader.Messages(mcap.UsingIndex(true), mcap.InOrder(mcap.LogTimeOrder))
	if err != nil {
		r.fail("indexed read: %v", err)
		return r
	}
	var ordered uint64
	var last uint64
	for {
		_, _, m, err := it.NextInto(nil)
		if err != nil {
			if !errors.Is(err, io.EOF) {
				r.fail("indexed read: %v", err)
			}
			break
		}
		if m.LogTime < last {
			r.fail("indexed log-time read went back in time at %d", m.LogTime)
		}
		last = m.LogTime
		ordered++
	}
	if ordered != linearTotal {
		r.fail("indexed read yields %d messages, the file holds %d", ordered, linearTotal)
	}
	return r
}

func checkChunk(r *report, data []byte, ci *mcap.ChunkIndex, channels map[uint16]*mcap.Channel) uint64 {
	start := ci.ChunkStartOffset
	end := start + ci.ChunkLength
	if end > uint64(len(data)) || data[start] != byte(mcap.OpChunk) {
		r.fail("chunk index at %d points at no chunk", start)
		return 0
	}
	if 9+binary.LittleEndian.Uint64(data[start+1:]) != ci.ChunkLength {
		r.fail("chunk at %d: length differs from its index", start)
		return 0
	}
	chunk, err := mcap.ParseChunk(data[start+9 : end])
	if err != nil {
		r.fail("chunk at %d: %v", start, err)
		return 0
	}
	if chunk.MessageStartTime != ci.MessageStartTime || chunk.MessageEndTime != ci.MessageEndTime ||
		chunk.Compression != string(ci.Compression) || chunk.UncompressedSize != ci.UncompressedSize ||
		uint64(len(chunk.Records)) != ci.CompressedSize {
		r.fail("chunk at %d: times, compression or sizes differ from its index", start)
	}
	var records []byte
	switch chunk.Compression {
	case "zstd":
		dec, _ := zstd.NewReader(nil)
		records, err = dec.DecodeAll(chunk.Records, nil)
		dec.Close()
	case "lz4":
		records, err = io.ReadAll(lz4.NewReader(bytes.NewReader(chunk.Records)))
	case "":
		records = chunk.Records
	default:
		err = fmt.Errorf("unknown compression %q", chunk.Compression)
	}
	if err != nil {
		r.fail("chunk at %d: %v", start, err)
		return 0
	}
	if crc32.ChecksumIEEE(records) != chunk.UncompressedCRC {
		r.fail("chunk at %d: CRC mismatch", start)
	}
	var n uint64
	for id, off := range ci.MessageIndexOffsets {
		if off+9 > uint64(len(data)) || data[off] != byte(mcap.OpMessageIndex) {
			r.fail("chunk at %d: message index of channel %d points at no message index", start, id)
			continue
		}
		l := binary.LittleEndian.Uint64(data[off+1:])
		idx, err := mcap.ParseMessageIndex(data[off+9 : off+9+l])
		if err != nil || idx.ChannelID != id {
			r.fail("chunk at %d: bad message index for channel %d", start, id)
			continue
		}
		for _, e := range idx.Records {
			if e.Offset+9 > uint64(len(records)) || records[e.Offset] != byte(mcap.OpMessage) {
				r.fail("chunk at %d: index entry at %d is not a message", start, e.Offset)
				continue
			}
			ml := binary.LittleEndian.Uint64(records[e.Offset+1:])
			m, err := mcap.ParseMessage(records[e.Offset+9 : e.Offset+9+ml])
			if err != nil || m.ChannelID != id || m.LogTime != e.Timestamp {
				r.fail("chunk at %d: index entry at %d does not match its message", start, e.Offset)
				continue
			}
			if channels[id] == nil {
				r.fail("chunk at %d: indexed channel %d is undefined", start, id)
			}
			n++
		}
	}
	return n
}

func compile(schema []byte) (*jsonschema.Schema, error) {
	doc, err := jsonschema.UnmarshalJSON(bytes.NewReader(schema))
	if err != nil {
		return nil, err
	}
	c := jsonschema.NewCompiler()
	if err := c.AddResource("schema.json", doc); err != nil {
		return nil, err
	}
	return c.Compile("schema.json")
}

func channelName(c *mcap.Channel) string {
	if c.Metadata["jointflow.invalid"] == "true" {
		return c.Topic + " (invalid payloads)"
	}
	return c.Topic
}

func oneLine(err error) string {
	return string(bytes.Join(bytes.Fields([]byte(err.Error())), []byte(" ")))
}
